"""Tokens: one operator token (REST and dashboard) and one token per car, kept in <data_dir>/tokens.json.

Tokens are generated on first use with `secrets.token_urlsafe` (never starting with "-", which a command line
would take for a flag) and compared in constant time. The file is written atomically with mode 0600. A car
token only authenticates its own car_id.
"""

from __future__ import annotations

import hmac
import json
import logging
import os
import re
import secrets
import threading
from pathlib import Path

from drivelab.core.errors import AuthError, DrivelabError

__all__ = ["AuthError", "TokenFileError", "TokenStore"]

log = logging.getLogger(__name__)

TOKENS_FILE = "tokens.json"
MIN_TOKEN_CHARS = 16
_WEAK = {"token", "secret", "changeme", "changethis", "password", "drivelab", "operator", "admin", "test"}
_CAR_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:-]{0,63}$")


def new_token() -> str:
    """32 URL-safe characters from 24 random bytes, never starting with '-' (a shell flag to argparse)."""
    while True:
        token = secrets.token_urlsafe(24)
        if not token.startswith("-"):
            return token


class TokenFileError(DrivelabError):
    """tokens.json exists but cannot be used."""


def is_weak(token: str) -> bool:
    """True for tokens that anyone could guess: short, or a well-known default."""
    return len(token) < MIN_TOKEN_CHARS or token.lower() in _WEAK


def _same(a: str, b: str) -> bool:
    return hmac.compare_digest(a.encode(), b.encode())


class TokenStore:
    """The operator token and per-car tokens of one data dir; thread-safe."""

    def __init__(self, data_dir: Path, operator_override: str | None = None) -> None:
        self.path = data_dir / TOKENS_FILE
        self._lock = threading.Lock()
        data = self._load()
        self.generated = "operator" not in data
        if self.generated:
            data["operator"] = new_token()
        data.setdefault("cars", {})
        self._data = data
        if self.generated:
            self._save()
        self.overridden = operator_override is not None
        self.operator_token: str = operator_override if operator_override is not None else data["operator"]

    def _load(self) -> dict:
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise TokenFileError(f"{self.path} is unreadable ({exc}); fix or remove it") from exc
        if not isinstance(data, dict) or not isinstance(data.get("cars", {}), dict):
            raise TokenFileError(f"{self.path} does not hold a token object")
        return data

    def _save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(self._data, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def check_operator(self, token: str | None) -> None:
        """Raise AuthError unless `token` is the operator token."""
        if token is None or not _same(token, self.operator_token):
            raise AuthError("missing or wrong operator token")

    def car_token(self, car_id: str) -> str:
        """The token of car_id, generated (and saved) on first request."""
        if not _CAR_ID.fullmatch(car_id):  # match() with `$` would let "car\n" through
            raise ValueError(f"invalid car id {car_id!r}")
        with self._lock:
            cars: dict[str, str] = self._data["cars"]
            if car_id not in cars:
                cars[car_id] = new_token()
                self._save()
                log.info("generated a token for car %s", car_id)
            return cars[car_id]

    def car_for_token(self, token: str | None) -> str:
        """The car_id a car token belongs to; raises AuthError. Every token is compared (constant time)."""
        found: str | None = None
        if token:
            for car_id, t in list(self._data["cars"].items()):
                if _same(token, t):
                    found = car_id
        if found is None:
            raise AuthError("missing or wrong car token")
        return found

    def car_ids(self) -> list[str]:
        return sorted(self._data["cars"])
