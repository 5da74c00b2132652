"""The typed client's models match the server's OpenAPI document, so the client fails CI when the API changes.

`SCHEMAS` names each client response model beside the OpenAPI component it mirrors; `ROUTES` names each
route the client calls beside the model it parses the answer with. For every pair the field names, which are
required and their types (primitive types, nullability, arrays, references to other mapped models) must
agree. The request helpers' keyword arguments are checked against the request bodies' schemas the same way
(names only: the server validates the values and answers 422).
"""

from __future__ import annotations

import inspect
from functools import cache
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel, TypeAdapter

from drivelab import client as c
from drivelab.core.runs import (
    LapResult,
    LapTimeSpeed,
    ModelPilot,
    RunResult,
    RunSpec,
    SearchResult,
    SearchSpec,
    SearchStep,
    TeacherPilot,
    TeacherSpeed,
    ThrottleSpeed,
    TurnMargin,
    TurnSummary,
)
from drivelab.core.viewer import CarPublic, ModelPushPublic, RecordingPublic, TargetPublic
from drivelab.core.wire import TrackOutline

# client model -> OpenAPI component schema name (the server's model of the same role)
SCHEMAS: dict[type[BaseModel], str] = {
    c.Health: "Health",
    c.ErrorPublic: "ErrorPublic",
    c.CommandPublic: "CommandPublic",
    c.CarTokenPublic: "CarTokenPublic",
    c.SessionPublic: "SessionPublic",
    c.FramePublic: "FramePublic",
    c.FramePage: "FramePage",
    c.EventPublic: "EventPublic",
    c.EventPage: "EventPage",
    c.LapRecord: "LapRecord",
    c.InfractionRecord: "InfractionRecord",
    c.LapStats: "LapStats",
    c.LapTable: "LapTable",
    c.JobProgress: "JobProgress",
    c.JobResult: "JobResult",
    c.RecordJobProgress: "RecordJobProgress",
    c.RecordJobResult: "RecordJobResult",
    c.JobPublic: "JobPublic",
    c.JobLog: "JobLog",
    c.ModelInputPublic: "ModelInputPublic",
    c.ModelPublic: "ModelPublic",
    c.ModelDetailPublic: "ModelDetailPublic",
    c.ReplayJobProgress: "ReplayJobProgress",
    c.ReplayModelResult: "ReplayModelResult",
    c.ReplayJobResult: "ReplayJobResult",
    c.RunProgress: "RunProgress",
    c.RunPublic: "RunPublic",
    c.CompareRun: "CompareRun",
    c.RunComparePublic: "RunComparePublic",
    c.RunDeleted: "RunDeleted",
    c.SearchProgress: "SearchProgress",
    c.SearchPublic: "SearchPublic",
    c.StudyStage: "StudyStage",
    c.StudyProgress: "StudyProgress",
    c.StudyFinding: "StudyFinding",
    c.StudyResult: "StudyResult",
    c.StudyPublic: "StudyPublic",
    c.StudyTable: "StudyTable",
    c.StudyDetailTable: "StudyDetailTable",
    c.StudySection: "StudySection",
    c.StudyReport: "StudyReport",
    # shared through drivelab.core: the server serves these very classes; checked all the same
    CarPublic: "CarPublic",
    TargetPublic: "TargetPublic",
    RecordingPublic: "RecordingPublic",
    ModelPushPublic: "ModelPushPublic",
    RunSpec: "RunSpec",
    RunResult: "RunResult",
    LapResult: "LapResult",
    TurnMargin: "TurnMargin",
    TurnSummary: "TurnSummary",
    SearchSpec: "SearchSpec",
    SearchStep: "SearchStep",
    SearchResult: "SearchResult",
    TeacherPilot: "TeacherPilot",
    ModelPilot: "ModelPilot",
    ThrottleSpeed: "ThrottleSpeed",
    TeacherSpeed: "TeacherSpeed",
    LapTimeSpeed: "LapTimeSpeed",
    TrackOutline: "TrackOutline",
}

# (method, path, status) -> what the client parses the answer as
ROUTES: dict[tuple[str, str, str], Any] = {
    ("get", "/api/health", "200"): c.Health,
    ("get", "/api/cars", "200"): list[CarPublic],
    ("get", "/api/cars/{car_id}", "200"): CarPublic,
    ("get", "/api/cars/{car_id}/track", "200"): TrackOutline,
    ("post", "/api/cars/{car_id}/token", "200"): c.CarTokenPublic,
    ("post", "/api/cars/{car_id}/commands", "200"): c.CommandPublic,
    ("post", "/api/cars/{car_id}/commands", "202"): c.CommandPublic,
    ("post", "/api/cars/{car_id}/estop", "200"): c.CommandPublic,
    ("get", "/api/cars/{car_id}/commands", "200"): list[c.CommandPublic],
    ("get", "/api/cars/{car_id}/commands/{command_id}", "200"): c.CommandPublic,
    ("get", "/api/cars/{car_id}/target", "200"): TargetPublic | None,
    ("put", "/api/cars/{car_id}/target", "200"): TargetPublic | None,
    ("get", "/api/cars/{car_id}/laps", "200"): c.LapTable,
    ("get", "/api/sessions/{session_id}/laps", "200"): c.LapTable,
    ("get", "/api/sessions", "200"): list[c.SessionPublic],
    ("post", "/api/sessions", "201"): c.SessionPublic,
    ("get", "/api/sessions/{session_id}", "200"): c.SessionPublic,
    ("patch", "/api/sessions/{session_id}", "200"): c.SessionPublic,
    ("post", "/api/sessions/{session_id}/stop", "200"): c.SessionPublic,
    ("delete", "/api/sessions/{session_id}", "200"): c.SessionPublic,
    ("post", "/api/sessions/{session_id}/restore", "200"): c.SessionPublic,
    ("get", "/api/sessions/{session_id}/events", "200"): c.EventPage,
    ("get", "/api/sessions/{session_id}/frames", "200"): c.FramePage,
    ("post", "/api/jobs", "201"): c.JobPublic,
    ("get", "/api/jobs", "200"): list[c.JobPublic],
    ("get", "/api/jobs/{job_id}", "200"): c.JobPublic,
    ("get", "/api/jobs/{job_id}/log", "200"): c.JobLog,
    ("post", "/api/jobs/{job_id}/cancel", "200"): c.JobPublic,
    ("get", "/api/models", "200"): list[c.ModelPublic],
    ("post", "/api/models", "201"): c.ModelDetailPublic,
    ("post", "/api/models", "200"): c.ModelDetailPublic,
    ("post", "/api/models/register", "201"): c.ModelDetailPublic,
    ("post", "/api/models/register", "200"): c.ModelDetailPublic,
    ("get", "/api/models/{model_id}", "200"): c.ModelDetailPublic,
    ("delete", "/api/models/{model_id}", "200"): c.ModelPublic,
    ("post", "/api/cars/{car_id}/model", "200"): c.CommandPublic,
    ("post", "/api/cars/{car_id}/model", "202"): c.CommandPublic,
    ("post", "/api/runs", "201"): c.RunPublic,
    ("get", "/api/runs", "200"): list[c.RunPublic],
    ("get", "/api/runs/{run_id}", "200"): c.RunPublic,
    ("post", "/api/runs/{run_id}/cancel", "200"): c.RunPublic,
    ("delete", "/api/runs/{run_id}", "200"): c.RunDeleted,
    ("get", "/api/runs/compare", "200"): c.RunComparePublic,
    ("post", "/api/runs/search", "201"): c.SearchPublic,
    ("get", "/api/runs/search", "200"): list[c.SearchPublic],
    ("get", "/api/runs/search/{search_id}", "200"): c.SearchPublic,
    ("post", "/api/runs/search/{search_id}/cancel", "200"): c.SearchPublic,
    ("delete", "/api/runs/search/{search_id}", "200"): c.RunDeleted,
    ("post", "/api/studies", "201"): c.StudyPublic,
    ("get", "/api/studies", "200"): list[c.StudyPublic],
    ("get", "/api/studies/{job_id}", "200"): c.StudyPublic,
    ("post", "/api/studies/{job_id}/cancel", "200"): c.StudyPublic,
    ("get", "/api/studies/{job_id}/report", "200"): c.StudyReport,
}

# request helper -> (the body's component schema, keyword arguments that are not body fields)
REQUESTS: dict[str, tuple[str, set[str]]] = {
    "start_training": ("TrainJobCreate", set()),
    "start_recording": ("RecordJobCreate", set()),
    "start_session": ("SessionCreate", set()),
    "set_target": ("TargetSet", {"car_id"}),
    "register_model": ("ModelRegister", {"timeout"}),
    "push_model": ("ModelPush", {"car_id", "wait", "timeout"}),
    "start_run": ("RunCreate", set()),
    "start_search": ("SearchCreate", set()),
    "start_study": ("StudyCreate", {"kind"}),
}
# a helper's argument named otherwise than the body field it fills
RENAMED = {"register_model": {"run_dir": "path"}}

REF = "#/components/schemas/"
JSON_TYPES = {"str": "string", "int": "integer", "float": "number", "bool": "boolean"}


@cache
def _openapi(tmp: str) -> dict[str, Any]:
    from server.app import create_app
    from server.settings import ServerSettings

    return create_app(ServerSettings.model_validate({"data_dir": tmp})).openapi()


@pytest.fixture
def openapi(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    return _openapi(str(tmp_path_factory.getbasetemp() / "client-openapi"))


def _client_name(name: str) -> str:
    """A client schema's $ref name as the server's component name (enums and unmapped names as they are)."""
    for model, schema in SCHEMAS.items():
        if model.__name__ == name:
            return schema
    return name


def shape(schema: dict[str, Any], rename: Any = lambda n: n) -> frozenset[str]:
    """A schema reduced to what both sides must agree on: primitive types, null, arrays, references."""
    if "$ref" in schema:
        return frozenset({"ref:" + rename(schema["$ref"].rsplit("/", 1)[-1])})
    for key in ("anyOf", "oneOf"):
        if key in schema:
            return frozenset().union(*(shape(s, rename) for s in schema[key]))
    if "allOf" in schema and len(schema["allOf"]) == 1:
        return shape(schema["allOf"][0], rename)
    if "const" in schema or "enum" in schema:
        return _literal(schema)
    kind = schema.get("type")
    if kind is None:
        return frozenset({"any"})
    kinds: list[str] = kind if isinstance(kind, list) else [kind]
    out = set()
    for k in kinds:
        if k == "array":
            items = schema.get("items")
            inner = (
                "tuple"
                if "prefixItems" in schema
                else ",".join(sorted(shape(items, rename)))
                if items
                else "any"
            )
            out.add(f"array<{inner}>")
        else:
            out.add(k)
    return frozenset(out)


def _literal(schema: dict[str, Any]) -> frozenset[str]:
    """A Literal or an enum: its values (a new status or kind on one side is drift)."""
    values = [schema["const"]] if "const" in schema else list(schema["enum"])
    return frozenset(f"{JSON_TYPES.get(type(v).__name__, type(v).__name__)}={v!r}" for v in values)


def _compatible(client: frozenset[str], server: frozenset[str]) -> bool:
    if client == server or "any" in client or "any" in server:
        return True
    # a dict in the client stands for an object the server describes as a model (JobPublic.params)
    loose = {s for s in server if s.startswith("ref:")}
    return "object" in client and (client - {"object"}) == (server - loose) and bool(loose)


def _component(openapi: dict[str, Any], name: str) -> dict[str, Any]:
    schemas = openapi["components"]["schemas"]
    for candidate in (f"{name}-Output", name):
        if candidate in schemas:
            return schemas[candidate]  # type: ignore[no-any-return]
    raise AssertionError(f"OpenAPI has no component schema {name!r} (a client model mirrors it)")


def model_drift(model: type[BaseModel], server: dict[str, Any]) -> list[str]:
    """What differs between a client model and the server's component schema (empty: they agree)."""
    mine = model.model_json_schema(mode="serialization", ref_template=REF + "{model}")
    name = model.__name__
    problems = []
    ours, theirs = mine.get("properties", {}), server.get("properties", {})
    for f in sorted(set(theirs) - set(ours)):
        problems.append(f"{name}: the server has field {f!r}, the client does not")
    for f in sorted(set(ours) - set(theirs)):
        problems.append(f"{name}: the client has field {f!r}, the server does not")
    for f in sorted(set(ours) & set(theirs)):
        a, b = shape(ours[f], _client_name), shape(theirs[f])
        if not _compatible(a, b):
            problems.append(f"{name}.{f}: client {sorted(a)}, server {sorted(b)}")
    req_ours, req_theirs = set(mine.get("required", [])), set(server.get("required", []))
    for f in sorted(req_theirs - req_ours):
        problems.append(f"{name}.{f}: required by the server, optional in the client")
    for f in sorted(req_ours - req_theirs):
        problems.append(f"{name}.{f}: required by the client, optional in the server")
    return problems


@pytest.mark.parametrize("model", list(SCHEMAS), ids=lambda m: m.__name__)
def test_client_model_matches_its_openapi_schema(model: type[BaseModel], openapi: dict[str, Any]) -> None:
    assert model_drift(model, _component(openapi, SCHEMAS[model])) == []


def test_every_model_the_client_references_is_mapped() -> None:
    """A nested model of a client model is mapped too, so it is compared and not taken on trust."""
    mapped = {m.__name__ for m in SCHEMAS}
    for model in SCHEMAS:
        defs = model.model_json_schema(mode="serialization").get("$defs", {})
        unmapped = [n for n, d in defs.items() if "properties" in d and n not in mapped]
        assert unmapped == [], f"{model.__name__} references unmapped models {unmapped}"


@pytest.mark.parametrize("route", list(ROUTES), ids=lambda r: f"{r[0].upper()} {r[1]} {r[2]}")
def test_client_parses_each_route_answer_with_the_mapped_model(
    route: tuple[str, str, str], openapi: dict[str, Any]
) -> None:
    method, path, status = route
    assert path in openapi["paths"], f"{path} is gone from the API"
    assert method in openapi["paths"][path], f"{method.upper()} {path} is gone from the API"
    answers = openapi["paths"][path][method]["responses"]
    assert status in answers, f"{method.upper()} {path} no longer answers {status}"
    server = answers[status]["content"]["application/json"]["schema"]
    mine = TypeAdapter(ROUTES[route]).json_schema(mode="serialization", ref_template=REF + "{model}")
    assert _compatible(shape(mine, _client_name), shape(server)), (mine, server)


@pytest.mark.parametrize("helper", list(REQUESTS))
def test_request_helpers_take_the_body_fields(helper: str, openapi: dict[str, Any]) -> None:
    schema_name, extra = REQUESTS[helper]
    body = _component(openapi, schema_name) if schema_name in openapi["components"]["schemas"] else None
    if body is None:  # request bodies carry the -Input suffix when they differ from the output
        body = openapi["components"]["schemas"][f"{schema_name}-Input"]
    fields = set(body["properties"]) - {"kind"}
    renamed = RENAMED.get(helper, {})
    params = {renamed.get(p, p) for p in inspect.signature(getattr(c.Client, helper)).parameters}
    params -= {"self"} | extra
    assert params == fields, f"{helper}: client {sorted(params - fields)}, server {sorted(fields - params)}"


def test_the_check_catches_drift(openapi: dict[str, Any]) -> None:
    """The comparison fails on a missing field, an extra one, a changed type and a changed required-ness."""

    class SessionPublic(c.SessionPublic):  # a field too many, a type changed, a required field optional
        extra_field: int
        frame_count: str  # type: ignore[assignment]
        name: str | None = None

    server = _component(openapi, "SessionPublic")
    problems = model_drift(SessionPublic, server)
    assert any("'extra_field', the server does not" in p for p in problems), problems
    assert any(p.startswith("SessionPublic.frame_count: client") for p in problems), problems
    assert any("name: required by the server" in p for p in problems), problems
    missing = {**server, "properties": {**server["properties"], "new": {"type": "string"}}}
    missing["required"] = [*server["required"], "new"]
    assert any("server has field 'new'" in p for p in model_drift(c.SessionPublic, missing))
    assert _compatible(shape({"type": "string"}), shape({"type": "string"}))
    assert not _compatible(shape({"type": "integer"}), shape({"type": "number"}))
    new_kind = {"type": "string", "enum": ["train", "record", "run"]}  # a job kind the client lacks
    assert not _compatible(shape({"type": "string", "enum": ["train", "record"]}), shape(new_kind))
    assert not _compatible(shape({"$ref": REF + "LapStats"}, _client_name), shape({"$ref": REF + "JobLog"}))


def test_client_imports_no_server_side_package(tmp_path: Path) -> None:
    """`import drivelab.client` on an install without the server extra: none of fastapi, torch, rerun."""
    import subprocess
    import sys

    code = (
        "import sys, drivelab.client\n"
        "bad = [m for m in ('fastapi', 'starlette', 'torch', 'rerun', 'server', 'trainer', 'car_agent',"
        " 'drivelab.sim') if m in sys.modules]\n"
        "print(bad); sys.exit(1 if bad else 0)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_client_extra_installs_every_package_the_client_imports(tmp_path: Path) -> None:
    """`pip install drivelab[client]` is enough for `import drivelab.client`: every top-level third-party
    module it loads is a core dependency or in the `client` extra (httpx and what it pulls in)."""
    import json
    import re
    import subprocess
    import sys
    import tomllib
    from importlib.metadata import PackageNotFoundError, requires

    project = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())["project"]
    declared = [*project["dependencies"], *project["optional-dependencies"]["client"]]
    names = {re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0].lower().replace("_", "-") for d in declared}
    assert "httpx" in names, project["optional-dependencies"]["client"]
    # what those distributions pull in themselves (httpx: httpcore, anyio, ...) is installed with them
    closure, todo = set(), list(names)
    while todo:
        name = todo.pop()
        if name in closure:
            continue
        closure.add(name)
        try:
            reqs = requires(name) or []
        except PackageNotFoundError:  # not installed here (a marker for another platform or Python)
            continue
        for req in reqs:
            if "extra ==" not in req:
                todo.append(re.split(r"[<>=!~\[; (]", req, maxsplit=1)[0].lower().replace("_", "-"))
    # import it with every other installed distribution hidden (as if only drivelab[client] were installed)
    code = (
        "import json, sys\n"
        "from importlib.metadata import packages_distributions\n"
        "allowed = set(json.loads(sys.argv[1]))\n"
        "hidden = {m for m, ds in packages_distributions().items()\n"
        "          if m not in ('drivelab', 'car_agent', 'server', 'trainer')\n"
        "          and not {d.lower().replace('_', '-') for d in ds} & allowed}\n"
        "class Hide:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in hidden:\n"
        "            raise ModuleNotFoundError(f'{name} (not installed by drivelab[client])', name=name)\n"
        "sys.meta_path.insert(0, Hide())\n"
        "import drivelab.client\n"
        "drivelab.client.Client('http://127.0.0.1:9').close()\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, json.dumps(sorted(closure))],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert done.returncode == 0, (
        f"drivelab[client] does not install what drivelab.client imports: {done.stderr}"
    )
