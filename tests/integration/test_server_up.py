"""`drivelab up`: the server plus a simulated car process; the car streams; Ctrl-C stops both cleanly."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_up_runs_server_and_simulated_car_and_stops_both(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "drivelab.cli", "up", "--port", str(port), "--data-dir", str(tmp_path)]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        car: dict = {}
        while time.monotonic() < deadline and not (car.get("connected") and (car.get("last_seq") or 0) > 10):
            time.sleep(0.2)
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            if not (tmp_path / "tokens.json").exists():
                continue
            token = json.loads((tmp_path / "tokens.json").read_text())["operator"]
            try:
                cars = httpx.get(f"{base}/api/cars", headers={"Authorization": f"Bearer {token}"}).json()
            except httpx.TransportError:
                continue
            car = next((c for c in cars if c["car_id"] == "sim-1"), {})
        assert car.get("backend") == "sim" and car["last_seq"] > 10
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
        out = proc.stdout.read().decode() if proc.stdout else ""
        assert f"http://127.0.0.1:{port}/#token={token}" in out
        car_token = json.loads((tmp_path / "tokens.json").read_text())["cars"]["sim-1"]
        assert car_token not in out and "/ws/car?token=***" in out  # the access log redacts tokens
        with pytest.raises(httpx.TransportError):
            httpx.get(f"{base}/api/health", timeout=1)
        match = re.search(r"simulated car sim-1 .*?\(pid (\d+)\)", out)
        assert match is not None, out
        with pytest.raises(ProcessLookupError):  # the car process is gone too (reaped by `up`)
            os.kill(int(match[1]), 0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if proc.stdout:
            proc.stdout.close()


def test_up_on_a_busy_port_fails_with_the_port_and_no_url(tmp_path: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        cmd = [sys.executable, "-m", "drivelab.cli", "up", "--port", str(port), "--data-dir", str(tmp_path)]
        t0 = time.monotonic()
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
        took = time.monotonic() - t0
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"port {port} on 127.0.0.1 is already in use" in out.stderr
    assert f"--port {port + 1}" in out.stderr and f"make up PORT={port + 1}" in out.stderr
    assert "http://" not in out.stdout + out.stderr and "token" not in out.stdout  # no URL, no token
    assert not (tmp_path / "tokens.json").exists()  # nothing was set up
    assert took < 30
