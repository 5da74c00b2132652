"""`drivelab server` (the lab server alone) and `drivelab up` (server + one simulated car process).

Only the standard library is imported at module level; the server's modules load inside the handlers.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("drivelab.server")

UP_CAR_ID = "sim-1"


def _add_server_args(p: argparse.ArgumentParser, *, host: str | None, port: int | None) -> None:
    p.add_argument("--host", default=host, help="interface to bind (default 127.0.0.1; others warn)")
    p.add_argument("--port", type=int, default=port, help="TCP port (default 8000)")
    p.add_argument("--data-dir", type=Path, help="sessions, database and tokens (default ./.drivelab)")
    p.add_argument("--database-url", help="SQLAlchemy URL (default: SQLite in the data dir)")
    p.add_argument("--web-dir", type=Path, help="dashboard files served at / (default: the repo's web/)")


def _settings(args: argparse.Namespace) -> Any:
    """ServerSettings from env (DRIVELAB_*) with the flags given on the command line on top."""
    from server.settings import ServerSettings

    overrides = {
        k: v
        for k, v in {
            "host": args.host,
            "port": args.port,
            "data_dir": args.data_dir,
            "database_url": args.database_url,
            "web_dir": args.web_dir,
        }.items()
        if v is not None
    }
    return ServerSettings(**overrides)


def _dashboard_url(settings: Any, token: str) -> str:
    host = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    return f"http://{host}:{settings.port}/#token={token}"


def _prepare(settings: Any) -> Any:
    """Open the token store, check the bind, and print how to reach the dashboard."""
    from server.app import check_exposure
    from server.auth import TokenStore

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    tokens = TokenStore(settings.data_dir, settings.operator_token)
    for w in check_exposure(settings, tokens):
        log.warning(w)
    print(f"drivelab server: data in {settings.data_dir.resolve()}", flush=True)
    print(f"  dashboard:      {_dashboard_url(settings, tokens.operator_token)}", flush=True)
    print(f"  operator token: {tokens.operator_token}", flush=True)
    return tokens


def run_server(args: argparse.Namespace) -> int:
    """Handler of `drivelab server`."""
    from server.app import UnsafeExposureError
    from server.runner import serve

    settings = _settings(args)
    try:
        _prepare(settings)
    except UnsafeExposureError as exc:
        print(f"drivelab server: {exc}", file=sys.stderr)
        return 2
    with contextlib.suppress(KeyboardInterrupt):  # uvicorn re-raises Ctrl-C after its clean shutdown
        serve(settings)
    return 0


def _car_command(args: argparse.Namespace, url: str, token: str) -> list[str]:
    return [
        sys.executable, "-m", "drivelab.cli", "car",
        "--server", url, "--token", token, "--backend", "sim", "--car-id", UP_CAR_ID,
    ]  # fmt: skip


def _stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 5.0) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout_s)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run_up(args: argparse.Namespace) -> int:
    """Handler of `drivelab up`: the server here, one simulated car as its own `drivelab car` process.

    The server runs in a thread so that Ctrl-C (or SIGTERM) lands here: the car stops first (its last
    frames still get acknowledged), then the server.
    """
    import uvicorn

    from server.app import UnsafeExposureError
    from server.runner import uvicorn_config

    settings = _settings(args)
    try:
        tokens = _prepare(settings)
    except UnsafeExposureError as exc:
        print(f"drivelab up: {exc}", file=sys.stderr)
        return 2
    car_token = tokens.car_token(UP_CAR_ID)
    server = uvicorn.Server(uvicorn_config(settings))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    car: subprocess.Popen[bytes] | None = None
    try:
        thread.start()
        deadline = time.monotonic() + 60
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                print("drivelab up: the server did not start (is the port in use?)", file=sys.stderr)
                return 1
            time.sleep(0.05)
        cmd = _car_command(args, f"http://127.0.0.1:{settings.port}", car_token)
        # Its own session: the terminal's Ctrl-C reaches only us, and we stop the car in order.
        car = subprocess.Popen(cmd, start_new_session=True)
        print(f"drivelab up: simulated car {UP_CAR_ID} (pid {car.pid}); Ctrl-C stops both", flush=True)
        while thread.is_alive():
            thread.join(0.5)
            if car.poll() is not None:
                print(f"drivelab up: the car process exited with {car.returncode}", file=sys.stderr)
                return 1
        return 1  # the server stopped on its own
    except KeyboardInterrupt:
        print("drivelab up: stopping the car, then the server", flush=True)
        return 0
    finally:
        if car is not None:
            _stop_process(car)
        server.should_exit = True
        thread.join(10)
        signal.signal(signal.SIGTERM, previous)


def add_commands(sub: Any) -> None:
    """Register `drivelab server` and `drivelab up`."""
    p = sub.add_parser(
        "server",
        help="run the lab server (REST API, dashboard, car websocket, recording)",
        description="Run the drivelab lab server. Settings come from DRIVELAB_* environment variables "
        "(e.g. DRIVELAB_DATA_DIR, DRIVELAB_DATABASE_URL) and these flags override them. Prints the "
        "dashboard URL with the operator token.",
    )
    _add_server_args(p, host=None, port=None)
    p.set_defaults(func=run_server)
    up = sub.add_parser(
        "up",
        help="server on 127.0.0.1:8000 plus one simulated car process",
        description="Start the lab server and one simulated car (a separate `drivelab car --backend sim` "
        "process, the same path as a real car); print the dashboard URL and the operator token. Ctrl-C "
        "stops both.",
    )
    _add_server_args(up, host="127.0.0.1", port=8000)
    up.set_defaults(func=run_up)


def main(argv: list[str] | None = None) -> int:
    """`python -m server.cli [server flags]`: the same as `drivelab server`."""
    parser = argparse.ArgumentParser(prog="python -m server.cli")
    _add_server_args(parser, host=None, port=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run_server(args)


if __name__ == "__main__":
    sys.exit(main())
