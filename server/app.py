"""The FastAPI app factory: create_app(settings); the lifespan opens the database, recorder and car hub."""

from __future__ import annotations

import asyncio
import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from drivelab.core.errors import DrivelabError
from server.adoption import adopt_all, log_report
from server.api.routes import adoption, cars, health, jobs, laps, rerun_export, sessions, tracks, tuning
from server.api.routes import models as model_routes
from server.api.routes import replays as replay_routes
from server.api.routes import rerun as rerun_routes
from server.api.routes import runs as run_routes
from server.api.routes import studies as study_routes
from server.auth import TokenStore, is_weak
from server.car_socket import car_endpoint
from server.commands import CommandLog
from server.db import Database
from server.frame_times import FrameTimes
from server.hub import CarHub
from server.jobs import JobManager
from server.lap_tracker import LapTracker
from server.laps import TableCache
from server.live_run import LiveRuns, LiveRunSettings
from server.recorder import Recorder
from server.registry import ModelRegistry
from server.request_limits import RefuseBeforeReading
from server.rerun_bridge import RerunService
from server.rrd_exports import RrdExports
from server.sessions_store import SessionReaders
from server.settings import ServerSettings
from server.tuner import LapTimeTuner
from server.viewer import viewer_endpoint

log = logging.getLogger(__name__)


class UnsafeExposureError(DrivelabError, RuntimeError):
    """Refusing to listen beyond loopback with a guessable operator token."""


def check_exposure(settings: ServerSettings, tokens: TokenStore) -> list[str]:
    """Warnings for a non-loopback bind; raises UnsafeExposureError when the operator token is weak."""
    if settings.loopback:
        return []
    if is_weak(tokens.operator_token):
        raise UnsafeExposureError(
            f"refusing to listen on {settings.host} with a weak operator token (DRIVELAB_OPERATOR_TOKEN): "
            "use at least 16 random characters, or unset it to use the generated one"
        )
    warnings = [
        f"listening on {settings.host}: anyone on this network who has a token can drive the cars; "
        "the tokens travel unencrypted over plain HTTP/ws, use a trusted lab network"
    ]
    if tokens.overridden:
        warnings.append("the operator token comes from settings, not the generated one: keep it secret")
    return warnings


async def _drivelab_error(request: Request, exc: Exception) -> JSONResponse:
    """Every DrivelabError a route lets through answers its own http_status, in FastAPI's error shape."""
    status = exc.http_status if isinstance(exc, DrivelabError) else 500
    if status >= 500:
        log.error("%s %s: %s: %s", request.method, request.url.path, type(exc).__name__, exc)
    return JSONResponse({"detail": str(exc)}, status_code=status)


async def _unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    """A bug or an unforeseen OS error: 500 in the one error shape (Starlette logs the traceback)."""
    log.error("%s %s: unexpected %s: %s", request.method, request.url.path, type(exc).__name__, exc)
    return JSONResponse({"detail": f"internal server error ({type(exc).__name__})"}, status_code=500)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    """422 in the API's one error shape: `detail` says what is wrong in words, `errors` lists each fault."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []
    first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
    where = ".".join(str(p) for p in first.get("loc", ()))
    faults = [
        {
            "loc": [str(p) for p in e.get("loc", ())],
            "msg": str(e.get("msg", "")),
            "type": str(e.get("type", "")),
        }
        for e in errors
    ]
    return JSONResponse({"detail": f"{where}: {first.get('msg')}", "errors": faults}, status_code=422)


def create_app(settings: ServerSettings) -> FastAPI:
    """Build the server app; nothing is opened until the lifespan starts."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        tokens = TokenStore(settings.data_dir, settings.operator_token)
        for w in check_exposure(settings, tokens):
            log.warning(w)
        db = Database(settings.db_url)
        recorder = Recorder(db, settings.sessions_dir, settings.trash_dir, sync_threads=settings.sync_threads)
        hub = CarHub(
            recorder,
            heartbeat_interval_s=settings.heartbeat_interval_s,
            command_timeout_s=settings.command_timeout_s,
            commit_interval_s=settings.commit_interval_s,
            ack_interval_s=settings.ack_interval_s,
            max_unsynced_bytes=settings.car_max_unsynced_bytes,
            session_interrupt_after_s=settings.session_interrupt_after_s,
        )
        readers = SessionReaders()
        job_manager = JobManager(
            db,
            settings.runs_dir.resolve(),
            settings.jobs_dir.resolve(),
            concurrency=settings.job_concurrency,
            threads=settings.job_threads,
            cancel_grace_s=settings.job_cancel_grace_s,
            data_dir=settings.data_dir.resolve(),
        )
        # Session folders without a row (headless recordings, a lost database): registered before any car
        # connects; folders that are not sessions are logged and left alone (server/adoption.py).
        log_report(adopt_all(db, settings.sessions_dir))
        app.state.settings = settings
        app.state.tokens = tokens
        app.state.db = db
        app.state.recorder = recorder
        app.state.hub = hub
        app.state.laps = LapTracker(hub)  # follows the cars through the hub's listeners
        app.state.frame_times = FrameTimes()
        app.state.session_laps = TableCache()  # sessions' lap tables derived lately
        app.state.tuner = tuner = LapTimeTuner(hub)  # target lap times, through the hub's listeners
        app.state.readers = readers
        app.state.rrd_exports = rrd_exports = RrdExports(settings.rrd_dir, on_close=settings.rrd_on_close)
        recorder.on_closed.append(rrd_exports.session_closed)  # the .rrd export on close (rrd_on_close)
        recorder.on_purged.append(rrd_exports.forget)  # a purged session's cached .rrd goes with it
        app.state.jobs = job_manager
        app.state.commands = commands = CommandLog(settings.commands_kept_per_car)
        app.state.registry = registry = ModelRegistry(
            db,
            settings.models_dir.resolve(),
            max_bytes=settings.model_max_bytes,
            register_roots=settings.model_register_roots,
            hub=hub,
            commands=commands,
            load_timeout_s=settings.model_load_timeout_s,
        )
        job_manager.registry = registry  # a training job's artifact is registered when it succeeds
        # live evaluation runs: tasks on this loop driving connected cars (server/live_run.py)
        app.state.live_runs = live_runs = LiveRuns(
            hub,
            recorder,
            db,
            tuner,
            push_model=registry.push_and_wait,
            settings=LiveRunSettings(
                stall_s=settings.live_run_stall_s, lap_timeout_s=settings.live_run_lap_timeout_s
            ),
        )
        # Rerun live views: the viewer process bound to settings.host and the bridge on the hub's listeners.
        # Started before the cars can connect; an exposure refusal or a busy port stops the server here.
        app.state.rerun = rerun = RerunService.start(settings, hub) if settings.rerun_enabled else None
        job_manager.start()
        await hub.start()
        await tuner.start()
        # Everything built so far (modules, app, ORM) lives as long as the process: keep it out of the
        # cyclic GC's full collections, which otherwise scan ~100k objects and stall every car for ~30 ms.
        gc.freeze()
        try:
            yield
        finally:
            await live_runs.close()  # each stops its car and stores its result, while the hub still runs
            await tuner.stop()
            registry.close()
            commands.close()
            await hub.stop()
            if rerun is not None:
                await asyncio.to_thread(rerun.close)  # flushes each car's recording, then stops the viewer
            await asyncio.to_thread(job_manager.close)  # waits up to the cancel grace per job
            await asyncio.to_thread(rrd_exports.close)  # before the recorder's: no export starts at shutdown
            recorder.close()
            readers.close()
            db.close()

    app = FastAPI(
        title="drivelab server",
        summary="Lab console for end-to-end driving: cars, commands, recording sessions, training jobs.",
        description="REST API of the drivelab lab server. Every route except /api/health needs the operator "
        "token as `Authorization: Bearer <token>`. Cars connect to the websocket /ws/car?token=<car token>; "
        "dashboards to /ws/viewer?token=<operator token>.",
        lifespan=lifespan,
    )
    app.add_exception_handler(DrivelabError, _drivelab_error)
    app.add_exception_handler(Exception, _unexpected_error)  # runs in ServerErrorMiddleware, which re-raises
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_middleware(RefuseBeforeReading)  # outermost: auth and body size before anything reads a body
    app.include_router(health.router)
    app.include_router(cars.router)
    app.include_router(tracks.router)
    app.include_router(adoption.router)  # POST /api/sessions/adopt, before /api/sessions/{id} routes
    app.include_router(sessions.router)
    app.include_router(laps.router)
    app.include_router(tuning.router)
    app.include_router(jobs.router)
    app.include_router(run_routes.router)
    app.include_router(replay_routes.router)
    app.include_router(study_routes.router)
    app.include_router(model_routes.router)
    app.include_router(rerun_export.router)
    app.include_router(rerun_routes.router)
    app.include_router(model_routes.artifact_router)
    app.include_router(model_routes.push_router)
    app.add_api_websocket_route("/ws/car", car_endpoint)
    app.add_api_websocket_route("/ws/viewer", viewer_endpoint)
    if settings.web_dir.is_dir():
        app.mount("/", StaticFiles(directory=settings.web_dir, html=True), name="web")
    else:
        log.warning("no dashboard at %s; serving the API only", settings.web_dir)
    return app
