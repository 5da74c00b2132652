"""Benchmark: wall time of `drivelab study speed --quick` and `delay --quick`, and how one stage scales out.

(a) `quick_speed_s`, `quick_delay_s`: each command as a user runs it (`python -m drivelab study KIND --quick
    --workers 2`, bars off) on a fresh study folder, timed from start to exit; the run's own summary is read
    back (every step computed, none cached, the report written). With this benchmark's `--quick` the studies
    run a scaled-down config instead (written out and passed as `--config`; the output says so).
(b) `scaleout_2_workers`: one stage of many independent steps (by default the speed study's train stage:
    folds x architectures x speeds models) timed alone with 1 and with 2 local workers. Its upstream steps
    come from run (a)'s cache (run once); each timed run gets a fresh cache holding a copy of only those
    upstream folders, and a pool whose worker processes were started (torch and OpenCV imported) before the
    clock starts. Runs alternate 1, 2, 1, 2, ... and the figure is the median of the per-pair ratios t1 / t2.
    Each run is checked: every upstream step found cached, every stage step computed and committed, and the
    stage's results identical between the runs (timings and generated model ids aside).
The machine's load moves both sides of a pair alike, not the two studies' wall times. Ends with one JSON line.
"""

from __future__ import annotations

import sys
from pathlib import Path

# This file is benchmarks/study.py: run as a script its folder comes first on sys.path, where "study" would
# name this file instead of the study package.
_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

from study.config import StudyConfig, parse_config, quick_config  # noqa: E402
from study.errors import StudyError  # noqa: E402
from study.executors import LocalExecutor  # noqa: E402
from study.graph import RESULT_FILE, Cache, Step, hashes, order  # noqa: E402
from study.run import study_module  # noqa: E402
from study.runner import run_steps  # noqa: E402

ROOT = _HERE.parent
VOLATILE = ("wall_s", "model_id")  # result keys that differ run to run by design: timings, generated ids


def scaled_down(kind: str) -> StudyConfig:
    """The benchmark's --quick config: the quick config's steps and tables on even less data."""
    base = quick_config(kind).model_dump(mode="json")
    if kind == "speed":
        base["teacher_model"] = {"speeds_m_s": [0.6, 1.2], "frames_per_speed": 200}
        for regime in base["speeds"].values():
            regime["frames"] = 600
        base.update(folds=3, periods=1, onpolicy_laps=1, train={**base["train"], "max_epochs": 1})
    else:
        base.update(
            train_frames=300,
            test_frames=100,
            shifts_ms=[-50, 0],
            compute_ms_list=[24.0],
            pipelined=[False],
            train={**base["train"], "max_epochs": 1},
            search={**base["search"], "laps_per_step": 1, "final_laps": 1},
        )
    return parse_config(base)


class RunFailed(Exception):
    """A study command did not finish as a fresh, complete run."""


def run_command(kind: str, out: Path, config: Path | None, workers: int) -> tuple[float, dict[str, Any]]:
    """`drivelab study KIND` in a fresh folder, timed; its summary, checked. Raises RunFailed."""
    cmd = [sys.executable, "-m", "drivelab", "study", kind, "--workers", str(workers), "--out", str(out)]
    cmd += ["--config", str(config)] if config is not None else ["--quick"]
    cmd += ["--no-bars", "--json"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RunFailed(
            f"`drivelab {' '.join(cmd[3:])}` exited {p.returncode} after {wall:.0f} s:\n{p.stderr[-3000:]}"
        )
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    steps = summary["steps"]
    if steps["cached"] != 0 or steps["computed"] == 0 or not Path(summary["report"]).is_file():
        raise RunFailed(f"study {kind}: not a fresh, complete run: {summary}")
    return wall, summary


def upstream_of(steps: list[Step], stage: str) -> tuple[list[Step], list[Step], int]:
    """The steps of `stage`, every step of other stages they depend on (transitively), in order, and how
    many of the stage's steps wait for another of its steps (the speed study's all-data models wait for its
    folds' best epochs)."""
    by_key = {s.key: s for s in steps}
    stage_steps = [s for s in order(steps) if s.stage == stage]
    if not stage_steps:
        raise SystemExit(f"no stage {stage!r}: the stages are {sorted({s.stage for s in steps})}")
    inside = {s.key for s in stage_steps}
    need: set[str] = set()
    todo = [d for s in stage_steps for d in s.deps.values()]
    while todo:
        key = todo.pop()
        if key not in need:
            need.add(key)
            todo.extend(by_key[key].deps.values())
    upstream = [s for s in order(steps) if s.key in need - inside]
    if any(s.stage == stage for s in upstream):
        raise SystemExit(f"stage {stage!r} depends on itself through another stage: time another stage")
    waiting = sum(1 for s in stage_steps if any(d in inside for d in s.deps.values()))
    return stage_steps, upstream, waiting


def stable(value: Any) -> Any:
    """A result without its timings and generated ids (VOLATILE keys, and rates: ``*_per_s``)."""
    if isinstance(value, dict):
        return {
            k: stable(v)
            for k, v in value.items()
            if k not in VOLATILE and not k.startswith("wall_s") and not k.endswith("_per_s")
        }
    if isinstance(value, list):
        return [stable(v) for v in value]
    return value


def warm(ex: LocalExecutor) -> None:
    """Start every worker process of the pool (spawning one imports torch and OpenCV: seconds) before timing:
    one sleep per worker, submitted together, so the pool must start them all."""
    pool = ex._pool  # the executor's ProcessPoolExecutor
    for f in [pool.submit(time.sleep, 0.5) for _ in range(ex.workers)]:
        f.result()


def time_stage(
    cfg: StudyConfig,
    stage: str,
    source: Path,
    work: Path,
    workers: tuple[int, ...],
    repeats: int,
) -> dict[str, Any]:
    """Time `stage` alone with each worker count, ABAB (module docstring)."""
    steps = study_module(cfg.kind).build_steps(cfg)
    digests = hashes(steps)
    stage_steps, upstream, waiting = upstream_of(steps, stage)
    src = Cache(source)
    missing = [s for s in upstream if src.load(s, digests[s.key]) is None]
    if missing:  # run (a) was skipped, or failed before them: compute the upstream once
        with_pool = LocalExecutor(2)
        try:
            run_steps(missing, src, with_pool, bars=False, threads=cfg.threads)
        finally:
            with_pool.close()
    times: dict[int, list[float]] = {w: [] for w in workers}
    reference: dict[str, Any] | None = None
    identical = True
    for rep in range(repeats):
        for w in workers:
            dest = Cache(work / f"run-{rep}-{w}")
            for s in upstream:
                shutil.copytree(src.folder(s, digests[s.key]), dest.folder(s, digests[s.key]))
            ex = LocalExecutor(w)
            try:
                warm(ex)
                t0 = time.perf_counter()
                outputs, stats = run_steps(
                    [*upstream, *stage_steps], dest, ex, bars=False, threads=cfg.threads
                )
                times[w].append(time.perf_counter() - t0)
                load = os.getloadavg()[0]
                print(
                    f"  run {rep + 1}, {w} worker(s): {times[w][-1]:.1f} s (load average {load:.1f})",
                    flush=True,
                )
            finally:
                ex.close()
            if (stats.cached, stats.computed, stats.failed) != (len(upstream), len(stage_steps), 0):
                raise SystemExit(
                    f"run {rep} with {w} worker(s): {stats.cached} cached, {stats.computed} computed, "
                    f"{stats.failed} failed; expected {len(upstream)}, {len(stage_steps)}, 0"
                )
            for s in stage_steps:
                if not (dest.folder(s, digests[s.key]) / RESULT_FILE).is_file():
                    raise SystemExit(f"run {rep} with {w} worker(s): {s.key} has no {RESULT_FILE}")
            results = {s.key: stable(outputs[s.key].result) for s in stage_steps}
            if reference is None:
                reference = results
            elif results != reference:
                identical = False
                diff = sorted(k for k in results if results[k] != reference[k])
                print(f"warning: run {rep} with {w} worker(s) differs in {diff[:5]}", file=sys.stderr)
            shutil.rmtree(work / f"run-{rep}-{w}")
    a, b = workers
    ratios = [t1 / t2 for t1, t2 in zip(times[a], times[b], strict=True)]
    return {
        "stage": f"{cfg.kind}:{stage}",
        "steps": len(stage_steps),
        "waiting_steps": waiting,
        "upstream_steps": len(upstream),
        "times_s": {str(w): [round(t, 2) for t in ts] for w, ts in times.items()},
        "ratios": [round(r, 3) for r in ratios],
        "scaleout": statistics.median(ratios),
        "identical_results": identical,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick", action="store_true", help="scaled-down study configs and one pair: about a minute"
    )
    ap.add_argument(
        "--repeats", type=int, help="pairs of 1- and 2-worker runs of the stage (default 3; 1 quick)"
    )
    ap.add_argument("--stage", default="speed:train", help="the stage to scale out, KIND:STAGE (speed:train)")
    ap.add_argument(
        "--keep", metavar="DIR", help="keep the study folders in DIR (default: a temporary folder)"
    )
    ap.add_argument("--no-studies", action="store_true", help="skip (a): time only the stage")
    args = ap.parse_args()
    repeats = args.repeats or (1 if args.quick else 3)
    kind, _, stage = args.stage.partition(":")
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="drivelab-bench-study-"))
    work.mkdir(parents=True, exist_ok=True)
    failed: list[str] = []
    try:
        label = "scaled-down configs (this benchmark's --quick)" if args.quick else "the --quick configs"
        load = os.getloadavg()[0]
        print(
            f"studies: {label}, 2 local workers, {os.cpu_count()} CPU(s) here (load average {load:.1f}); "
            f"folders in {work}"
        )
        walls: dict[str, float | None] = {}
        configs = {k: scaled_down(k) if args.quick else quick_config(k) for k in ("speed", "delay")}
        for k, cfg in configs.items():
            walls[k] = None
            if args.no_studies:
                continue
            config_file = None
            if args.quick:
                config_file = work / f"{k}.json"
                config_file.write_text(json.dumps(cfg.model_dump(mode="json"), indent=1), encoding="utf-8")
            try:
                wall, summary = run_command(k, work / k, config_file, workers=2)
            except RunFailed as exc:
                failed.append(f"study {k}")
                print(f"  drivelab study {k:<5} FAILED: {exc}", file=sys.stderr)
                print(f"  drivelab study {k:<5}   failed (its error is above, on stderr)")
                continue
            walls[k] = wall
            print(
                f"  drivelab study {k:<5} {wall:8.1f} s  ({summary['steps']['computed']} steps; "
                f"the run's own wall time {summary['wall_s']} s)"
            )
        cfg = configs[kind] if kind in configs else scaled_down(kind) if args.quick else quick_config(kind)
        try:
            scale = time_stage(cfg, stage, work / kind / "cache", work / "scaleout", (1, 2), repeats)
        except StudyError as exc:  # the upstream steps it had to compute failed
            raise SystemExit(f"stage {kind}:{stage}: {exc}") from None
        print(
            f"stage {scale['stage']}: {scale['steps']} steps ({scale['waiting_steps']} of them wait for "
            f"others of the stage; {scale['upstream_steps']} upstream steps copied into each fresh cache), "
            f"{repeats} interleaved pair(s), workers started first"
        )
        for w, ts in scale["times_s"].items():
            runs = ", ".join(f"{t:.1f}" for t in ts)
            print(f"  {w} worker(s)  {statistics.median(ts):8.1f} s  (runs: {runs})")
        spread = f"({min(scale['ratios']):.2f}-{max(scale['ratios']):.2f})"
        print(f"  scale-out with 2 workers (median t1/t2)  {scale['scaleout']:.2f} x  {spread}  goal >= 1.7")
        print(f"  results identical across runs: {scale['identical_results']}")
        if not scale["identical_results"]:
            failed.append("identical results")
        figures = {
            "quick_speed_s": round(walls["speed"], 1) if walls["speed"] is not None else None,
            "quick_delay_s": round(walls["delay"], 1) if walls["delay"] is not None else None,
            "scaleout_2_workers": round(scale["scaleout"], 2),
            "scaleout_stage": scale["stage"],
            "scaleout_steps": scale["steps"],
            "scaleout_times_s": scale["times_s"],
            "scaleout_ratios": scale["ratios"],
            "identical_results": scale["identical_results"],
            "configs": "scaled-down" if args.quick else "quick",
            "cpus": os.cpu_count(),
            "load_average": [round(load, 2), round(os.getloadavg()[0], 2)],  # 1-minute, at start and end
            "failed": failed,
        }
        print(json.dumps(figures))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    if failed:
        sys.exit(1)


if __name__ == "__main__":
    main()
