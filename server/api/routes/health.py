"""GET /api/health: liveness without auth."""

from __future__ import annotations

from fastapi import APIRouter

from server.models import Health

router = APIRouter(tags=["health"])


@router.get("/api/health", response_model=Health)
def health() -> Health:
    """The server is up; no token needed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("drivelab")
    except PackageNotFoundError:
        v = "0+unknown"
    return Health(version=v)
