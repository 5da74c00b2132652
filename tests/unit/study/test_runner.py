"""The study runner: steps in dependency order on real worker processes, cached by the hash of their
inputs, a failed step reported with what it blocked, and a killed run resumed without recomputing anything
finished."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from study.errors import StudyError
from study.executors import LOG_FILE, LocalExecutor
from study.graph import RESULT_FILE, Cache, Step, hashes, order
from study.runner import ProgressLog, StudyIncomplete, run_steps

FN = "tests.unit.study.core_steps:number"
ROOT = Path(__file__).resolve().parents[3]


def chain(ledger: Path, n: int = 4, **extra: object) -> list[Step]:
    """a0 -> a1 -> ... and b (independent)."""
    steps = [Step("b", "other", FN, {"name": "b", "value": 100, "ledger": str(ledger)})]
    for i in range(n):
        deps = {"prev": f"a{i - 1}"} if i else {}
        steps.append(
            Step(
                f"a{i}", "chain", FN, {"name": f"a{i}", "value": i + 1, "ledger": str(ledger), **extra}, deps
            )
        )
    return steps


def ran(ledger: Path) -> list[str]:
    return ledger.read_text().split() if ledger.exists() else []


@pytest.fixture(scope="module")
def executor():
    ex = LocalExecutor(2)
    yield ex
    ex.close()


def test_order_and_hashes_follow_dependencies(tmp_path: Path) -> None:
    steps = chain(tmp_path / "l")
    assert [s.key for s in order(list(reversed(steps)))].index("a0") < [
        s.key for s in order(list(reversed(steps)))
    ].index("a3")
    h = hashes(steps)
    changed = [
        Step(s.key, s.stage, s.fn, {**s.params, "value": 9} if s.key == "a2" else s.params, s.deps)
        for s in steps
    ]
    h2 = hashes(changed)
    assert [k for k in h if h[k] != h2[k]] == [
        "a2",
        "a3",
    ]  # the changed step and what is below it, nothing else


def test_bad_graphs_are_refused(tmp_path: Path) -> None:
    with pytest.raises(StudyError, match="cycle"):
        order([Step("x", "s", FN, {}, {"d": "y"}), Step("y", "s", FN, {}, {"d": "x"})])
    with pytest.raises(StudyError, match="not a step"):
        order([Step("x", "s", FN, {}, {"d": "nope"})])
    with pytest.raises(StudyError, match="two steps"):
        order([Step("x", "s", FN), Step("x", "s", FN)])
    with pytest.raises(StudyError, match="plain JSON"):
        Step("x", "s", FN, {"p": object()})
    with pytest.raises(StudyError, match="key"):
        Step("Bad Key", "s", FN)


def test_runs_in_order_caches_and_recomputes_only_what_changed(
    tmp_path: Path, executor: LocalExecutor
) -> None:
    ledger = tmp_path / "ledger"
    cache = Cache(tmp_path / "cache")
    outputs, stats = run_steps(chain(ledger), cache, executor, bars=False)
    assert outputs["a3"].result["value"] == 1 + 2 + 3 + 4
    assert outputs["b"].result["value"] == 100
    assert (outputs["a3"].path / "value.txt").read_text() == "10"
    assert stats.computed == 5 and stats.cached == 0
    assert sorted(ran(ledger)) == ["a0", "a1", "a2", "a3", "b"]
    # the same steps again: nothing runs
    outputs, stats = run_steps(chain(ledger), cache, executor, bars=False)
    assert stats.computed == 0 and stats.cached == 5 and all(o.cached for o in outputs.values())
    assert len(ran(ledger)) == 5
    # one changed parameter: that step and the ones below it
    steps = [
        Step(s.key, s.stage, s.fn, {**s.params, "value": 7} if s.key == "a2" else s.params, s.deps)
        for s in chain(ledger)
    ]
    outputs, stats = run_steps(steps, cache, executor, bars=False)
    assert ran(ledger)[5:] == ["a2", "a3"]
    assert outputs["a3"].result["value"] == 1 + 2 + 7 + 4


def test_a_failed_step_blocks_only_what_needs_it(tmp_path: Path, executor: LocalExecutor) -> None:
    ledger = tmp_path / "ledger"
    steps = [
        Step(s.key, s.stage, s.fn, {**s.params, "fail": True} if s.key == "a1" else s.params, s.deps)
        for s in chain(ledger)
    ]
    log = tmp_path / "progress.jsonl"
    with pytest.raises(StudyIncomplete) as info:
        run_steps(steps, Cache(tmp_path / "cache"), executor, bars=False, log=ProgressLog(log))
    exc = info.value
    assert (
        "a1" in str(exc) and "asked to fail" in str(exc) and "2 step(s) below them were not run" in str(exc)
    )
    assert set(exc.outputs) == {"a0", "b"}
    assert sorted(ran(ledger)) == ["a0", "a1", "b"]
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    status = {x["key"]: x["status"] for x in lines if x["event"] == "step"}
    assert status == {"a0": "done", "b": "done", "a1": "failed", "a2": "skipped", "a3": "skipped"}
    # the traceback is in the failed step's log, named in the message
    log_path = Path(str(exc).split("(log: ")[1].split(")")[0])
    assert log_path.name == LOG_FILE and "ValueError" in log_path.read_text()
    # fixed, it resumes: the finished steps are not run again
    run_steps(chain(ledger), Cache(tmp_path / "cache"), executor, bars=False)
    assert sorted(ran(ledger)[3:]) == ["a1", "a2", "a3"]


def test_a_step_appears_whole_or_not_at_all(tmp_path: Path) -> None:
    cache = Cache(tmp_path)
    s = Step("x", "s", FN, {"value": 1})
    digest = hashes([s])["x"]
    partial = cache.partial(s, digest)
    (partial / "half.bin").write_bytes(b"1")
    assert cache.load(s, digest) is None  # only in .partial: not done
    cache.clear_partial()
    assert not partial.exists()
    out = cache.commit(s, digest, cache.partial(s, digest), {"v": float("inf")}, {})
    assert out.result == {"v": None}  # infinity is None in strict JSON
    assert (out.path / RESULT_FILE).is_file() and cache.load(s, digest) is not None


KILLED_RUN = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from study.executors import LocalExecutor
    from study.graph import Cache, Step
    from study.runner import ProgressLog, run_steps
    if __name__ == "__main__":  # spawned workers import this module again
        ledger, cache, log = sys.argv[1], sys.argv[2], sys.argv[3]
        steps = [
            Step(f"s{i}", "work", "tests.unit.study.core_steps:number",
                 {"name": f"s{i}", "value": i, "ledger": ledger, "sleep": 0.4})
            for i in range(8)
        ]
        ex = LocalExecutor(1)
        try:
            run_steps(steps, Cache(cache), ex, bars=False, log=ProgressLog(log))
        finally:
            ex.close(cancel=True)
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("how", [signal.SIGKILL, signal.SIGINT])
def test_a_killed_run_resumes_without_recomputing_what_finished(tmp_path: Path, how: signal.Signals) -> None:
    ledger, cache, log = tmp_path / "ledger", tmp_path / "cache", tmp_path / "progress.jsonl"
    script = tmp_path / "run.py"
    script.write_text(KILLED_RUN)
    args = [sys.executable, str(script), str(ledger), str(cache), str(log)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(args, cwd=ROOT, env=env, start_new_session=True)
    deadline = time.monotonic() + 60
    done: list[str] = []
    while time.monotonic() < deadline:
        done = (
            [x["key"] for x in map(json.loads, log.read_text().splitlines()) if x.get("status") == "done"]
            if log.exists()
            else []
        )
        if len(done) >= 3:
            break
        time.sleep(0.05)
    assert len(done) >= 3, "the run did not get going"
    os.kill(proc.pid, how)
    proc.wait(timeout=30)
    if how == signal.SIGKILL:
        os.killpg(proc.pid, signal.SIGKILL)  # its orphaned worker, as a crash would leave it
    finished = {
        p.name.split("-")[0] for p in (cache / "steps" / "work").iterdir() if (p / RESULT_FILE).is_file()
    }
    assert finished and len(finished) < 8
    before = ran(ledger)
    subprocess.run(args, cwd=ROOT, env=env, check=True, timeout=120)
    again = ran(ledger)[len(before) :]
    assert not set(again) & finished, "a finished step ran again"
    assert sorted(set(before) | set(again)) == [f"s{i}" for i in range(8)]
    statuses = [json.loads(x) for x in log.read_text().splitlines()]
    last_start = max(i for i, x in enumerate(statuses) if x["event"] == "start")
    cached = {x["key"] for x in statuses[last_start:] if x.get("status") == "cached"}
    assert cached == finished
