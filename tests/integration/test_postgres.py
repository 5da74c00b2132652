"""The server on PostgreSQL: a throwaway cluster in tmp_path, selected by the database URL alone."""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
import sqlalchemy

from tests.integration.conftest import LiveServer
from tests.integration.test_server_sessions import _record


def _pg_bin(name: str) -> str:
    found = shutil.which(name) or next(iter(sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))), None)
    if found is None:
        pytest.fail(f"PostgreSQL's {name} is not installed (make test installs Debian's postgresql)")
    return found


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def postgres_url() -> Iterator[str]:
    """A PostgreSQL server on 127.0.0.1, ephemeral port, throwaway cluster removed after the test."""
    # Not under tmp_path: pytest's base folder is private to root, and the cluster may run as another user.
    root = Path(tempfile.mkdtemp(prefix="drivelab-pg-"))
    # initdb and postgres refuse to run as root: as root, run them as an unprivileged user.
    as_user: list[str] = []
    if os.geteuid() == 0:
        shutil.chown(root, user="nobody")
        as_user = ["runuser", "-u", "nobody", "--"]
    data, port = root / "data", _free_port()
    subprocess.run(
        [*as_user, _pg_bin("initdb"), "-D", str(data), "-A", "trust", "-U", "drivelab", "--no-sync"],
        check=True,
        capture_output=True,
    )
    pg_ctl = [*as_user, _pg_bin("pg_ctl"), "-D", str(data)]
    opts = f"-k {root} -p {port} -c listen_addresses=127.0.0.1 -c fsync=off"
    start = [*pg_ctl, "-o", opts, "-l", str(root / "log"), "-w", "start"]
    subprocess.run(start, check=True, capture_output=True)
    try:
        yield f"postgresql+psycopg://drivelab@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*pg_ctl, "-m", "immediate", "stop"], capture_output=True, timeout=30)
        shutil.rmtree(root, ignore_errors=True)


def test_sessions_live_in_postgresql(postgres_url: str, server_factory: Callable[..., LiveServer]) -> None:
    server = server_factory(database_url=postgres_url)
    sid = _record(server, "car-pg", 8)
    with httpx.Client(base_url=server.base_url, headers=server.headers) as c:
        listed = c.get("/api/sessions").json()
        assert [(s["session_id"], s["frame_count"]) for s in listed] == [(sid, 8)]
    # The metadata is in PostgreSQL, not in a SQLite file.
    engine = sqlalchemy.create_engine(postgres_url)
    try:
        with engine.connect() as conn:
            names = sqlalchemy.inspect(conn).get_table_names()
            assert names, "no tables were created in PostgreSQL"
            table = next(n for n in names if "session" in n)
            count = conn.execute(sqlalchemy.text(f"select count(*) from {table}")).scalar_one()
            assert count == 1
    finally:
        engine.dispose()
    assert not list(server.data_dir.rglob("*.sqlite*")), "SQLite was used despite the PostgreSQL URL"
