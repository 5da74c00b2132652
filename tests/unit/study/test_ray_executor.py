"""The Ray executor on a real local Ray instance: the same results and files as the local executor, the
dependencies' files carried through the object store (each folder put once), a failed step reported with
its log, cached steps not run again, threads per step as asked, and cancelling that does not hang."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import ray

from study.errors import StudyError
from study.executors import LOG_FILE, LocalExecutor, StepCall
from study.graph import PARTIAL_DIR, Cache, Step
from study.ray_executor import RayExecutor, pack, unpack, wants_cuda
from study.runner import StudyIncomplete, run_steps

ROOT = Path(__file__).resolve().parents[3]
TOY = "tests.study_toy_steps"

pytestmark = pytest.mark.slow  # a Ray instance takes a few seconds to start


@pytest.fixture(scope="module")
def ray_instance():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture
def executor(ray_instance):
    ex = RayExecutor("auto", workers=2)  # this process's connection: the instance above
    yield ex
    ex.close(cancel=True)


def diamond(ledger: Path | None) -> list[Step]:
    """a, b -> c (reads both); a, c -> d; b alone -> e: three steps share dependency folders."""
    lg = str(ledger) if ledger else ""
    return [
        Step("a", "make", f"{TOY}:make", {"name": "a", "seed": 1, "n": 5000, "ledger": lg}),
        Step("b", "make", f"{TOY}:make", {"name": "b", "seed": 2, "n": 5000, "ledger": lg}),
        Step("c", "mix", f"{TOY}:combine", {"name": "c", "weight": 0.5, "ledger": lg}, {"x": "a", "y": "b"}),
        Step("d", "mix", f"{TOY}:combine", {"name": "d", "weight": 2.0, "ledger": lg}, {"x": "a", "y": "c"}),
        Step("e", "mix", f"{TOY}:combine", {"name": "e", "ledger": lg}, {"x": "b"}),
    ]


def without_wall(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "wall_s"}


def files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name not in (LOG_FILE, "result.json")
    }


def test_same_results_and_files_as_the_local_executor(tmp_path: Path, executor: RayExecutor) -> None:
    local = LocalExecutor(2)
    try:
        want, _ = run_steps(diamond(None), Cache(tmp_path / "local"), local, bars=False)
    finally:
        local.close()
    got, stats = run_steps(diamond(None), Cache(tmp_path / "ray"), executor, bars=False)
    assert stats.computed == 5 and stats.failed == 0
    assert sorted(got) == sorted(want)
    for key in want:
        assert without_wall(got[key].result) == without_wall(want[key].result), key
        assert files(got[key].path) == files(want[key].path), key  # byte for byte, step.json included
        assert got[key].path.is_relative_to(tmp_path / "ray")
    # c and d read their dependencies' files: the mix of a's and b's numbers, as the files say
    a = np.load(got["a"].path / "sub" / "x.npy")
    b = np.load(got["b"].path / "sub" / "x.npy")
    np.testing.assert_allclose(np.load(got["c"].path / "sub" / "x.npy"), a + 0.5 * b)
    assert got["d"].result["from"] == ["a", "a+b"]
    assert (got["a"].path / LOG_FILE).read_text().strip() == "a: 5000 numbers"  # the worker's log came back
    # each dependency folder went into the object store once: a, b, c (a and b are each used twice)
    assert executor.folders_put == 3
    partial = tmp_path / "ray" / PARTIAL_DIR
    assert not partial.exists() or not any(partial.iterdir())  # every step was committed


def test_cached_steps_are_not_run_again(tmp_path: Path, executor: RayExecutor) -> None:
    ledger = tmp_path / "ledger"
    first, s1 = run_steps(diamond(ledger), Cache(tmp_path / "c"), executor, bars=False)
    assert s1.computed == 5 and sorted(ledger.read_text().split()) == ["a", "b", "c", "d", "e"]
    again, s2 = run_steps(diamond(ledger), Cache(tmp_path / "c"), executor, bars=False)
    assert (s2.cached, s2.computed) == (5, 0)
    assert len(ledger.read_text().split()) == 5  # nothing ran again
    assert {k: v.result for k, v in again.items()} == {k: v.result for k, v in first.items()}
    # a changed step reruns with what is below it, from the cached folders of the rest
    changed = [
        Step(s.key, s.stage, s.fn, {**s.params, "weight": 3.0} if s.key == "c" else s.params, s.deps)
        for s in diamond(ledger)
    ]
    _, s3 = run_steps(changed, Cache(tmp_path / "c"), executor, bars=False)
    assert (s3.cached, s3.computed) == (3, 2)
    assert ledger.read_text().split()[5:] == ["c", "d"]


def test_a_failing_step_is_reported_with_its_log(tmp_path: Path, executor: RayExecutor) -> None:
    steps = [
        Step("a", "make", f"{TOY}:make", {"name": "a", "seed": 1}),
        Step("bad", "mix", f"{TOY}:fail", {"name": "bad"}, {"x": "a"}),
        Step("below", "mix", f"{TOY}:combine", {"name": "below"}, {"x": "bad"}),
        Step("ok", "mix", f"{TOY}:combine", {"name": "ok"}, {"x": "a"}),
    ]
    with pytest.raises(StudyIncomplete) as info:
        run_steps(steps, Cache(tmp_path / "c"), executor, bars=False)
    err = info.value
    assert [f.key for f in err.failed] == ["bad"]
    assert "RuntimeError: bad was asked to fail" in str(err) and "1 step(s) below them" in str(err)
    assert sorted(err.outputs) == ["a", "ok"]
    # its partial folder holds what it wrote and its log, traceback included, brought back from the worker
    log = Path(str(err.failed[0]).split("(log: ")[1].rstrip(")"))
    assert log.is_file() and log.parent.is_relative_to(tmp_path)
    text = log.read_text()
    assert "about to fail" in text and "Traceback" in text and "RuntimeError" in text
    assert (log.parent / "partial.txt").read_text() == "half done"


def test_a_dead_worker_is_reported_after_one_retry(tmp_path: Path, executor: RayExecutor) -> None:
    ledger = tmp_path / "ledger"
    steps = [
        Step("dies", "t", f"{TOY}:crash", {"name": "dies", "ledger": str(ledger)}),
        Step("fine", "t", f"{TOY}:make", {"name": "fine", "seed": 0}),
    ]
    with pytest.raises(StudyIncomplete) as info:
        run_steps(steps, Cache(tmp_path / "c"), executor, bars=False)
    assert [f.key for f in info.value.failed] == ["dies"]
    assert "the worker died: RayWorkerLost" in str(info.value)
    assert sorted(info.value.outputs) == ["fine"]
    assert ledger.read_text().split() == ["dies", "dies"]  # run once more (MAX_RETRIES), then reported


def test_threads_per_step_as_on_the_local_executor(tmp_path: Path, executor: RayExecutor) -> None:
    steps = [Step(f"t{i}", "t", f"{TOY}:threads", {"seed": i}) for i in range(2)]
    local = LocalExecutor(1)
    try:
        want, _ = run_steps(steps, Cache(tmp_path / "local"), local, bars=False, threads=2)
    finally:
        local.close()
    got, _ = run_steps(steps, Cache(tmp_path / "ray"), executor, bars=False, threads=2)
    for key in ("t0", "t1"):
        assert got[key].result["torch_threads"] == 2 == want[key].result["torch_threads"]
        assert got[key].result["value"] == want[key].result["value"]
        assert got[key].result["omp"] == "2"


def test_cancel_stops_running_and_queued_steps_without_hanging(tmp_path: Path, ray_instance) -> None:
    ex = RayExecutor("auto", workers=2)
    ledger = tmp_path / "ledger"
    out = tmp_path / "out"
    futures = []
    for i in range(4):  # two run, two wait for a CPU
        (out / str(i)).mkdir(parents=True)
        params = {"name": f"s{i}", "seconds": 60.0, "ledger": str(ledger)}
        futures.append(ex.submit(StepCall(f"s{i}", f"{TOY}:sleep", params, {}, str(out / str(i)))))

    def started() -> list[int]:
        lines = ledger.read_text().splitlines() if ledger.exists() else []
        return [int(line.split()[2]) for line in lines if line.startswith("start")]

    deadline = time.monotonic() + 60
    while len(started()) < 2:
        assert time.monotonic() < deadline, "the steps never started"
        time.sleep(0.1)
    t0 = time.monotonic()
    ex.close(cancel=True)
    assert time.monotonic() - t0 < 15
    assert all(f.cancelled() for f in futures)
    pids = started()
    assert len(pids) == 2  # the queued two never started
    deadline = time.monotonic() + 20
    while any(alive(pid) for pid in pids):  # the running two were stopped, not left sleeping
        assert time.monotonic() < deadline, f"workers {pids} still run their steps"
        time.sleep(0.2)
    assert "end" not in ledger.read_text()
    with pytest.raises(StudyError, match="closed"):
        ex.submit(StepCall("x", f"{TOY}:sleep", {"seconds": 0}, {}, str(out / "0")))


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_step_asking_for_cuda_fails_clearly_without_a_gpu(tmp_path: Path, executor: RayExecutor) -> None:
    if executor.cluster_gpus:
        pytest.skip("this Ray instance has a GPU")
    assert wants_cuda({"train": {"device": "cuda"}}) and wants_cuda({"device": "cuda:0"})
    assert not wants_cuda({"train": {"device": "auto"}}) and not wants_cuda({"device": "cpu"})
    steps = [Step("g", "t", f"{TOY}:threads", {"seed": 0, "train": {"device": "cuda"}})]
    with pytest.raises(StudyIncomplete, match="asks for device cuda, but the Ray cluster"):
        run_steps(steps, Cache(tmp_path / "c"), executor, bars=False)


def test_a_step_asking_for_more_cpus_than_the_cluster_has_fails_clearly(
    tmp_path: Path, executor: RayExecutor
) -> None:
    steps = [Step("t", "t", f"{TOY}:threads", {"seed": 0})]
    with pytest.raises(StudyIncomplete, match=r"asks for 3 CPU\(s\) \(threads\), but the Ray cluster"):
        run_steps(steps, Cache(tmp_path / "c"), executor, bars=False, threads=3)  # the instance has 2


def test_pack_and_unpack_round_trip(tmp_path: Path) -> None:
    src = tmp_path / "src"
    (src / "a" / "b").mkdir(parents=True)
    (src / "a" / "b" / "f.bin").write_bytes(bytes(range(256)) * 10)
    (src / "top.txt").write_text("x")
    unpack(pack(src), tmp_path / "dst")
    assert files(tmp_path / "dst") == files(src)


def test_without_ray_the_executor_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(StudyError, match=r"pip install 'drivelab\[cluster\]'"):
        RayExecutor("local", workers=1)


def test_an_unreachable_cluster_is_a_clear_error() -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = (
        "import json\n"
        "from study.errors import StudyError\n"
        "from study.ray_executor import RayExecutor\n"
        "try:\n"
        f"    RayExecutor('127.0.0.1:{port}')\n"
        "except StudyError as exc:\n"
        "    print(json.dumps(str(exc)))\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60, check=False
    )
    assert p.returncode == 0, p.stderr
    message = json.loads(p.stdout.strip().splitlines()[-1])
    assert message.startswith(f"cannot reach a Ray cluster at 127.0.0.1:{port}: ")
    assert "Traceback" not in p.stderr
