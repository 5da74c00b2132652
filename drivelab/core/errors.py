"""The one error base of drivelab: every package's errors derive from it and carry how a boundary answers.

A websocket endpoint closes with `close_code`; a REST route answers `http_status` with the error's message
(server.app maps every DrivelabError in one handler). Subclasses override the two where they differ; each
package documents its own subtree at the top of its errors' module:

    DrivelabError                         1011 / 500
    ├── AuthError                         4401 / 401   missing or wrong token (car and server share it)
    ├── NotFoundError                     4404 / 404   a session, car, job or file that is not there
    ├── ConflictError                     4409 / 409   the state does not allow it now (already recording)
    ├── drivelab.core.wire.WireError      4400 / 400   a message that breaks the car or viewer protocol
    ├── drivelab.core.recording.RecordingError         the session format (its own tree)
    ├── drivelab.core.artifact.ArtifactError  - / 422  a model artifact that cannot be used
    ├── drivelab.sim.SimError                          the simulator (track files, configuration)
    ├── car_agent errors                               link, guard, pilots, hardware backends
    ├── server errors                                  recorder, hub, jobs
    └── trainer.errors.TrainerError                    datasets, splits, models, runs
"""

from __future__ import annotations

CLOSE_SERVER_ERROR = 1011  # websocket "internal error"


class DrivelabError(Exception):
    """Base of every drivelab error; `close_code` and `http_status` say how a boundary reports it."""

    close_code: int = CLOSE_SERVER_ERROR
    http_status: int = 500


class AuthError(DrivelabError):
    """Missing or wrong token (operator or car)."""

    close_code = 4401
    http_status = 401


class NotFoundError(DrivelabError):
    """What the request names does not exist (or is deleted)."""

    close_code = 4404
    http_status = 404


class ConflictError(DrivelabError):
    """The request is valid but the current state does not allow it (already recording, car busy, ...)."""

    close_code = 4409
    http_status = 409
