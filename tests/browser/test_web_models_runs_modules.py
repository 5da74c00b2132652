"""The models and runs pages' pure parts in chromium: the registry's facts as text, a push's state in words,
the run spec the form builds (validated by the server's own RunCreate / SearchCreate), ∞ for no clean lap,
the lap-time plot's points, and the one top-bar nav."""

from __future__ import annotations

from typing import Any

import pytest

pytestmark = pytest.mark.browser


def test_model_facts(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const m = await import('/js/model_facts.js');
          const push = {model_id: 'm1', command_id: 'c1', started_at: 100, finished_at: 101.25};
          return {
            bytes: [m.formatBytes(261), m.formatBytes(12345), m.formatBytes(4567890), m.formatBytes(-1)],
            sha: [m.shortSha('deca3b98bff761637a148ce3'), m.shortSha(null)],
            input: [m.describeInput({height: 120, width: 160, frames: 1}),
                    m.describeInput({height: 66, width: 200, frames: 3})],
            shift: [m.describeShift(50), m.describeShift(0), m.describeShift(-100)],
            metrics: [m.describeMetrics({val_mae: 0.123456, best: null, n: 12}), m.describeMetrics({})],
            none: m.describePush(null),
            pending: m.describePush({...push, state: 'pending', error: null, finished_at: null}),
            loaded: m.describePush({...push, state: 'loaded', error: null}),
            failed: m.describePush({...push, state: 'failed', error: 'sha256 mismatch'}),
          };
        }"""
    )
    assert out["bytes"] == ["261 B", "12.3 kB", "4.57 MB", "–"]
    assert out["sha"] == ["deca3b98bff7", "–"]
    assert out["input"] == ["160×120, 1 frame", "200×66, 3 frames"]
    assert out["shift"] == ["+50 ms", "0 ms", "-100 ms"]
    assert out["metrics"] == ["val_mae 0.1235 · best null · n 12", "–"]
    assert out["none"] == {"state": "none", "text": "–"}
    assert out["pending"]["state"] == "pending" and "pending" in out["pending"]["text"]
    assert out["loaded"] == {"state": "loaded", "text": "m1: loaded in 1.3 s"}
    assert out["failed"]["state"] == "failed"
    assert "sha256 mismatch" in out["failed"]["text"] and "kept its old model" in out["failed"]["text"]


def test_a_failed_answer_reads_the_servers_error_shape(modules: Any) -> None:
    """api.js's httpError, which the upload's XHR shares with fetch: the detail (a string or a validation
    list), else the start of the body, else the status text; a 401 is an AuthError."""
    out = modules.evaluate(
        """async () => {
          const a = await import('/js/api.js');
          const err = (status, text, statusText = '') => {
            const e = a.httpError('upload m.zip', {status, statusText}, text);
            return [e.name, e.message, e.status, e.detail, e instanceof a.ApiError];
          };
          return [err(422, '{"detail": "no card.json"}'),
                  err(422, '{"detail": [{"loc": ["body", "path"], "msg": "too short"}]}'),
                  err(401, '', 'Unauthorized'),
                  err(502, 'bad gateway', 'Bad Gateway')];
        }"""
    )
    assert out == [
        ["ApiError", "upload m.zip: 422 no card.json", 422, "no card.json", True],
        ["ApiError", "upload m.zip: 422 body.path: too short", 422, "body.path: too short", True],
        ["AuthError", "upload m.zip: 401 Unauthorized", 401, "Unauthorized", True],
        ["ApiError", "upload m.zip: 502 bad gateway", 502, "bad gateway", True],
    ]


FORM = {
    "pilot": "teacher", "predictive": False, "speedKind": "teacher_speed", "speedValue": "2", "delay": "50",
    "compute": "24", "pipelined": True, "laps": "3", "track": "", "seed": "7", "name": " eval A ",
    "executor": "headless", "carId": "",
}  # fmt: skip


def test_the_run_form_builds_bodies_the_server_accepts(modules: Any) -> None:
    from server.run_models import RunCreate, SearchCreate

    out = modules.evaluate(
        """async (form) => {
          const f = await import('/js/run_facts.js');
          const tryBuild = (v) => { try { return f.buildRunBody(v); } catch (e) { return e.message; } };
          return {
            teacher: f.buildRunBody(form),
            model: f.buildRunBody({...form, pilot: 'm-1', speedKind: 'throttle', speedValue: '0.35',
                                   compute: '', track: 'tartu17', name: ''}),
            live: f.buildRunBody({...form, speedKind: 'lap_time', speedValue: '14', executor: 'live',
                                  carId: 'sim-1'}),
            noCar: tryBuild({...form, executor: 'live', carId: ''}),
            notNumber: tryBuild({...form, laps: ''}),
            search: f.buildSearchBody({pilot: 'teacher', variable: 'teacher_speed', start: '1', step: '0.4',
              limit: '', lapsPerStep: '2', regularHits: '2', finalLaps: '25', delay: '0', seed: '0'}),
            searchLimit: f.buildSearchBody({pilot: 'm-1', variable: 'throttle', start: '0.3', step: '0.05',
              limit: '0.6', lapsPerStep: '1', regularHits: '1', finalLaps: '5', delay: '100', seed: '3'}),
          };
        }""",
        FORM,
    )
    teacher = RunCreate.model_validate(out["teacher"])
    assert teacher.spec.speed.kind == "teacher_speed" and teacher.spec.speed.m_s == 2.0  # type: ignore[union-attr]
    assert teacher.spec.delay_ms == 50 and teacher.spec.pipelined and teacher.spec.laps == 3
    assert teacher.spec.seed == 7 and teacher.spec.name == "eval A" and teacher.spec.track is None
    model = RunCreate.model_validate(out["model"])
    assert model.spec.pilot.kind == "model" and model.spec.compute_ms is None
    assert model.spec.track == "tartu17" and model.spec.name is None
    live = RunCreate.model_validate(out["live"])
    assert live.executor == "live" and live.car_id == "sim-1" and live.spec.speed.kind == "lap_time"
    assert out["noCar"] == "a live run needs a connected car: choose one"
    assert out["notNumber"] == "laps: give a number"
    search = SearchCreate.model_validate(out["search"])
    assert search.spec.limit is None and search.spec.final_laps == 25
    limited = SearchCreate.model_validate(out["searchLimit"])
    assert limited.spec.limit == 0.6 and limited.spec.pilot.kind == "model"


def test_run_figures_as_text_and_the_lap_plot(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const f = await import('/js/run_facts.js');
          const laps = [{lap: 2, lap_time_s: 8.5523, infractions: 0, clean: true},
                        {lap: 3, lap_time_s: 9.1, infractions: 2, clean: false}];
          const plot = f.lapPlot([{label: 'a', laps}, {label: 'b', laps: laps.slice(0, 1)}]);
          const spec = {pilot: {kind: 'teacher'}, speed: {kind: 'teacher_speed', m_s: 2}, laps: 3,
                        delay_ms: 50, pipelined: false};
          const running = {status: 'running', spec, result: null,
                           progress: {phase: 'driving', laps_done: 1, laps_total: 3, sim_time_s: 20.4}};
          return {
            mean: [f.formatMeanClean(null), f.formatMeanClean(8.54921), f.formatMeanClean(undefined)],
            per10: [f.formatPer10(0), f.formatPer10(16.666), f.formatPer10(null)],
            pilot: [f.describePilot({kind: 'teacher', predictive: true}),
                    f.describePilot({kind: 'model', model_id: 'm1'})],
            speed: [f.describeSpeed({kind: 'throttle', throttle: 0.35}),
                    f.describeSpeed({kind: 'lap_time', target_s: 14, start: 0.3}),
                    f.describeSpeed(spec.speed)],
            laps: f.describeLaps(running),
            status: f.describeStatus(running),
            done: f.describeStatus({...running, status: 'succeeded'}),
            share: f.progressShare(running),
            marks: plot.marks,
            t: Array.from(plot.data.t),
            second: Array.from(plot.data.columns.run1).map((v) => Number.isNaN(v) ? null : v),
            options: {t0: plot.options.t0, t1: plot.options.t1, yMin: plot.options.yMin,
                      yMax: plot.options.yMax, unit: plot.options.timeUnit,
                      traces: plot.options.traces.map((t) => t.label)},
          };
        }"""
    )
    assert out["mean"] == ["∞", "8.549 s", "–"]
    assert out["per10"] == ["0.0", "16.7", "–"]
    assert out["pilot"] == ["teacher (predictive)", "model m1"]
    assert out["speed"] == ["throttle 0.35", "lap time 14 s, from 0.3", "teacher speed 2 m/s"]
    assert (
        out["laps"] == "1 / 3"
        and out["status"] == "running: driving, 20 s sim"
        and out["done"] == "succeeded"
    )
    assert abs(out["share"] - 1 / 3) < 1e-9
    assert out["marks"] == [
        {"series": 0, "lap": 1, "time": 8.5523, "infractions": 0, "clean": True},
        {"series": 0, "lap": 2, "time": 9.1, "infractions": 2, "clean": False},
        {"series": 1, "lap": 1, "time": 8.5523, "infractions": 0, "clean": True},
    ]
    assert out["t"] == [1, 2] and out["second"] == [8.5523, None]
    opts = out["options"]
    assert opts["t0"] == 0.5 and opts["t1"] == 2.5 and opts["unit"] == "lap" and opts["traces"] == ["a", "b"]
    assert opts["yMin"] < 8.5523 < 9.1 < opts["yMax"]


def test_the_nav_marks_the_current_page(modules: Any) -> None:
    out = modules.evaluate(
        """async () => {
          const { renderNav } = await import('/js/topbar.js');
          const nav = document.createElement('nav');
          nav.dataset.current = 'runs';
          renderNav(nav);
          let refused = null;
          try { const bad = document.createElement('nav'); bad.dataset.current = 'nope'; renderNav(bad); }
          catch (e) { refused = e.message; }
          return {
            links: [...nav.querySelectorAll('a')].map((a) => [a.textContent, a.getAttribute('href'),
                                                               a.getAttribute('aria-current')]),
            refused,
          };
        }"""
    )
    assert out["links"] == [
        ["Cars", "./", None],
        ["Sessions", "sessions.html", None],
        ["Models", "models.html", None],
        ["Runs", "runs.html", "page"],
        ["Studies", "studies.html", None],
    ]
    assert out["refused"] == "topbar: unknown current page nope"
