"""FastAPI dependencies as Annotated aliases: app state objects and operator authentication.

All are `async def`: they only read app.state, and sync dependencies would each cost a threadpool hop.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.auth import AuthError, TokenStore
from server.db import Database
from server.hub import CarHub
from server.jobs import JobManager
from server.recorder import Recorder
from server.sessions_store import SessionReaders
from server.settings import ServerSettings

_bearer = HTTPBearer(auto_error=False, description="the operator token printed at start-up")


async def get_settings(request: Request) -> ServerSettings:
    return request.app.state.settings  # type: ignore[no-any-return]


async def get_hub(request: Request) -> CarHub:
    return request.app.state.hub  # type: ignore[no-any-return]


async def get_db(request: Request) -> Database:
    return request.app.state.db  # type: ignore[no-any-return]


async def get_recorder(request: Request) -> Recorder:
    return request.app.state.recorder  # type: ignore[no-any-return]


async def get_tokens(request: Request) -> TokenStore:
    return request.app.state.tokens  # type: ignore[no-any-return]


async def get_readers(request: Request) -> SessionReaders:
    return request.app.state.readers  # type: ignore[no-any-return]


async def get_jobs(request: Request) -> JobManager:
    return request.app.state.jobs  # type: ignore[no-any-return]


async def require_operator(
    request: Request, creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    """401 unless the request carries `Authorization: Bearer <operator token>`."""
    # async on purpose: sync dependencies take a threadpool hop on every request (the e-stop path).
    try:
        request.app.state.tokens.check_operator(creds.credentials if creds else None)
    except AuthError as exc:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, str(exc), headers={"WWW-Authenticate": "Bearer"}
        ) from exc


SettingsDep = Annotated[ServerSettings, Depends(get_settings)]
HubDep = Annotated[CarHub, Depends(get_hub)]
DbDep = Annotated[Database, Depends(get_db)]
RecorderDep = Annotated[Recorder, Depends(get_recorder)]
TokensDep = Annotated[TokenStore, Depends(get_tokens)]
ReadersDep = Annotated[SessionReaders, Depends(get_readers)]
JobsDep = Annotated[JobManager, Depends(get_jobs)]
Operator = [Depends(require_operator)]
