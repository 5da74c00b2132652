"""Regenerate every measured table and figure of docs/sim.md from the code: `python -m drivelab.sim.docgen`.

Each generated block of docs/sim.md (docgen_core: `<!-- generated:NAME -->` ... `<!-- /generated:NAME -->`)
has one function here that measures what the block shows, with the simulator as it is now, and says beside
each figure whether it is **calibrated** (a parameter was set so that this figure matches the paper: the
match proves nothing) or **validated** (nothing was tuned to it: the comparison with the paper is a test of
the model) or simply **measured** (the paper has no such figure). `make sim-docs` runs it; `--only a,b`
regenerates some blocks, `--check` exits 1 when the cheap blocks (those computed from the code without
driving) differ from the file, which a test does on every CI run. The driven blocks take a few minutes in all.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import inspect
import io
import json
import math
import statistics
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

from car_agent.compute_time import PAPER_MEAN_S, PAPER_P99_S, ComputeTimes
from car_agent.drive import DelayConfig, StepRecord
from drivelab.sim import characterize, physics, variance
from drivelab.sim.config import SimConfig
from drivelab.sim.docgen_core import Generator, fill, stale, table
from drivelab.sim.physics import CarParams
from drivelab.sim.session import drive_laps
from drivelab.sim.teacher import REGIMES, PaceWander, SpeedPlan
from drivelab.sim.variance import LabVariance

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "sim.md"
IMG = ROOT / "docs" / "img"

# The paper's figures (../shared/paper.tex: Methods and Results).
PAPER_LAPS = {"slow": (24.25, 1.9), "fast": (14.85, 0.8), "expert": (8.33, 0.414)}  # mean, sd (s)
PAPER_MSD = {"slow": 22.4, "fast": 38.2}

SWEEP_SPEEDS = (0.8, 1.2, 1.6, 2.2, 2.8)
SWEEP_DELAYS_MS = (0, 25, 50, 75, 100, 150, 200)
SWEEP_LAPS = 3
VARIANCE_SEEDS = (0, 1, 2, 3, 4)
MSD_SEEDS = (0, 1, 2)  # one lap each


def _f(x: float, digits: int = 2) -> str:
    return "∞" if not math.isfinite(x) else f"{x:.{digits}f}"


# --- cheap blocks: computed from the code, no driving -------------------------------------------------------
def _field_comments() -> dict[str, str]:
    """Each CarParams field's trailing comment in physics.py (its source and range)."""
    source = inspect.getsource(physics)
    tree = ast.parse(source)
    lines = source.splitlines()
    out: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == "CarParams":
            for stmt in node.body:
                if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
                    line = lines[stmt.lineno - 1]
                    text = line.split("#", 1)[1].strip() if "#" in line else ""
                    above = stmt.lineno - 2
                    while above >= 0 and lines[above].strip().startswith("#"):
                        if lines[above].strip().startswith("# ---"):
                            break
                        above -= 1
                    # a comment block right above the field explains it further
                    block = " ".join(
                        ln.strip().lstrip("#").strip() for ln in lines[above + 1 : stmt.lineno - 1]
                    )
                    out[stmt.target.id] = f"{text}; {block}" if text and block else (text or block)
    return out


def params_block() -> str:
    comments = _field_comments()
    p = CarParams()
    rows = [[f"`{f.name}`", f"{getattr(p, f.name):g}", comments.get(f.name, "")] for f in fields(CarParams)]
    derived = [
        [
            "turning diameter (outer wheel)",
            f"{p.turning_diameter:.2f} m",
            "the paper: below 1.4 m (calibrated: max_steer_deg)",
        ],
        [
            "understeer gradient",
            f"{math.degrees(p.understeer_gradient):.3f} deg per m/s²",
            "derived from the tyres, the mass split and mu",
        ],
    ]
    return (
        table(["parameter", "default", "source, range (physics.py)"], rows)
        + "\n"
        + table(["derived", "value", "note"], derived)
    )


def variance_block() -> str:
    pace = PaceWander(0)
    rows = [
        [
            "`compute`",
            f"lognormal, mean = nominal, p99 = nominal × {PAPER_P99_S / PAPER_MEAN_S:.3f}",
            f"the paper's mean {PAPER_MEAN_S * 1e3:.0f} ms, p99 {PAPER_P99_S * 1e3:.0f} ms (calibrated)",
        ],
        [
            "`start_pose`",
            f"±{variance.START_ALONG_M * 100:.0f} cm along, ±{variance.START_ACROSS_M * 100:.0f} cm across, "
            f"±{variance.START_YAW_DEG:g}° heading",
            "put down by hand on a tape mark (chosen)",
        ],
        [
            "`friction`",
            f"dust patches grip × {variance.FRICTION_DUST[0]:g}-{variance.FRICTION_DUST[1]:g} (radius "
            f"{variance.FRICTION_DUST_RADIUS_M[0]:g}-{variance.FRICTION_DUST_RADIUS_M[1]:g} m), "
            "cleaned tiles × "
            f"{variance.FRICTION_CLEAN[0]:g}-{variance.FRICTION_CLEAN[1]:g}; "
            f"{variance.FRICTION_DUST_SHARE:.0%} dust",
            "a lab floor (chosen)",
        ],
        [
            "`servo`",
            f"trim ±{variance.SERVO_TRIM_DEG:g}°, backlash {variance.SERVO_BACKLASH_DEG[0]:g}-"
            f"{variance.SERVO_BACKLASH_DEG[1]:g}°",
            "a hobby servo after a lab's calibration (chosen)",
        ],
        [
            "`battery`",
            f"start charge × {variance.START_CHARGE_FRACTION[0]:g}-{variance.START_CHARGE_FRACTION[1]:g}",
            "packs swapped when the car slows (chosen)",
        ],
        [
            "`pace`",
            f"target speed × (1 + OU), sd {pace.sd:.1%}, correlation {pace.tau_s:g} s",
            "the operator's lap-time spread (calibrated, below)",
        ],
    ]
    return table(["source", "size", "why"], rows)


# --- driven blocks ------------------------------------------------------------------------------------------
def regimes_block() -> str:
    rows = []
    for name, plan in REGIMES.items():
        clean = drive_laps(10, config=SimConfig(variance=LabVariance.none()), plan=plan)
        mean_clean = statistics.fmean(clean.flying_lap_times)
        laps: list[float] = []
        within: list[float] = []
        hits = 0
        for seed in VARIANCE_SEEDS:
            r = drive_laps(6, config=SimConfig(seed=seed), plan=plan)
            laps += r.flying_lap_times
            within.append(statistics.stdev(r.flying_lap_times))
            hits += len(r.infractions)
        paper_mean, paper_sd = PAPER_LAPS[name]
        kind = f"{plan.speed:g} m/s " + ("profile" if plan.profile else "constant")
        rows.append(
            [
                f"`{name}`",
                kind,
                f"{mean_clean:.2f} s",
                f"{paper_mean:.2f} s",
                f"{statistics.fmean(laps):.2f} ± {statistics.stdev(laps):.2f} s",
                f"{statistics.fmean(within):.2f} s",
                f"± {paper_sd:g} s",
                str(hits),
            ]
        )
    return (
        table(
            [
                "regime",
                "plan",
                "lap, no variance (calibrated)",
                "the paper",
                "lap ± sd, lab variance (sd calibrated)",
                "sd within one seed",
                "the paper",
                "wall hits",
            ],
            rows,
        )
        + f"\nNo variance: 10 laps, seed 0, laps 2-10. Lab variance: seeds {VARIANCE_SEEDS[0]}-"
        f"{VARIANCE_SEEDS[-1]}, 6 laps each, laps 2-6 ({len(VARIANCE_SEEDS) * 5} laps per regime; the sd "
        "pools the seeds, as sessions on different days would; within one seed: the mean of the per-seed "
        "sds); wall hits over those runs. 24 ms nominal compute (drawn per frame with lab variance).\n"
    )


def capability_block() -> str:
    cap = characterize.capability_lap()
    tried = [
        [
            f"{t['plan']['lat_accel']:g} m/s²" if isinstance(t.get("plan"), dict) else str(t.get("plan")),
            _f(float(t["lap_time_s"])),
            str(t["hits"]),
        ]
        for t in cap.tried
    ]
    verdict = "holds" if cap.lap_time_s < PAPER_LAPS["expert"][0] else "FAILS"
    return (
        f"Fastest clean lap on tartu17: **{_f(cap.lap_time_s)} s** (predictive teacher, no lab variance) "
        f"against the paper's expert mean {PAPER_LAPS['expert'][0]} s: the capability check {verdict} "
        "(validated: nothing was tuned to it).\n\n"
        + table(["corner budget (speed profile, cap 4 m/s)", "mean flying lap", "wall hits"], tried)
    )


def steering_block() -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = characterize.steering_curve()
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    rows = []
    for speed, points in curves.items():
        ay = [pt.lat_accel for pt in points]
        ax.plot(ay, [pt.wheel_deg for pt in points], marker="o", label=f"{speed:g} m/s")
        ax.plot(ay, [pt.kinematic_deg for pt in points], linestyle=":", color="grey")
        last = points[-1]
        rows.append(
            [
                f"{speed:g} m/s",
                f"{last.lat_accel:.2f} m/s²",
                f"{last.wheel_deg:.1f}°",
                f"{last.wheel_deg - last.kinematic_deg:+.2f}°",
                f"{last.sideslip_deg:+.2f}°",
            ]
        )
    ax.set_xlabel("lateral acceleration (m/s²)")
    ax.set_ylabel("wheel angle (deg)")
    ax.set_title("steady circles: wheel angle needed (dotted: kinematic, no slip)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(IMG / "sim-steering-curve.png")
    plt.close(fig)
    return (
        table(
            ["speed", "largest steady lateral accel.", "wheel angle", "beyond kinematic", "body slip"], rows
        )
        + "\n![steering versus lateral acceleration](img/sim-steering-curve.png)\n"
    )


def turn_shift_block() -> str:
    shifts = characterize.turn_shift()
    rows = [
        [
            str(t.turn),
            t.direction,
            f"{t.peak_slow_deg:.1f}°",
            f"{t.peak_fast_deg:.1f}°",
            f"{t.peak_fast_deg - t.peak_slow_deg:+.2f}°",
            f"{t.earlier_cm:+.1f} cm",
        ]
        for t in shifts
    ]
    slow, fast = REGIMES["slow"].speed, REGIMES["fast"].speed
    return (
        table(
            [
                "turn",
                "direction",
                f"peak, slow {slow:g} m/s",
                f"peak, fast {fast:g} m/s",
                "fast − slow",
                "fast turns in earlier by",
            ],
            rows,
        )
        + "\nThe plain teacher, second lap of two, seed 0, no lab variance; onset = where the command first "
        "reaches half the slow teacher's peak. Measured (the paper's Figure 6 shows the same kind of shift "
        "for its teacher model, without numbers).\n"
    )


def _sweep(pipelined: bool, predictive: bool = False) -> dict[tuple[float, int], int]:
    out = {}
    for speed in SWEEP_SPEEDS:
        for delay in SWEEP_DELAYS_MS:
            r = drive_laps(
                SWEEP_LAPS,
                config=SimConfig(variance=LabVariance.none()),
                plan=SpeedPlan(speed),
                delay=DelayConfig(compute="nominal", artificial_delay_s=delay / 1e3, pipelined=pipelined),
                predictive=predictive,
            )
            out[(speed, delay)] = len(r.infractions)
    return out


def _sweep_table(hits: dict[tuple[float, int], int]) -> str:
    rows = []
    for speed in SWEEP_SPEEDS:
        counts = [hits[(speed, d)] for d in SWEEP_DELAYS_MS]
        largest = None
        for d, c in zip(SWEEP_DELAYS_MS, counts, strict=True):
            if c:
                break
            largest = d
        rows.append([f"{speed:g} m/s", *map(str, counts), "none" if largest is None else f"{largest} ms"])
    return table(
        ["speed", *[f"{d}" for d in SWEEP_DELAYS_MS[:-1]], f"{SWEEP_DELAYS_MS[-1]} ms", "largest clean"], rows
    )


def sweep_block() -> str:
    one = _sweep(False)
    piped = _sweep(True)
    pred = _sweep(False, predictive=True)
    spatial = []
    for speed in SWEEP_SPEEDS:
        largest = None
        for d in SWEEP_DELAYS_MS:
            if one[(speed, d)]:
                break
            largest = d
        if largest is not None:
            # total latency: nominal compute + added delay + transport, at this speed
            spatial.append(speed * (0.024 + largest / 1e3 + CarParams().actuator_delay))
    span = f"{min(spatial):.2f}-{max(spatial):.2f} m" if spatial else "none"
    return (
        f"Wall hits in {SWEEP_LAPS} laps of the plain teacher at a constant target speed, by added delay "
        "(ms; on top of 24 ms nominal compute and 30 ms transport), seed 0, no lab variance. One frame at a "
        "time (the paper's car):\n\n"
        + _sweep_table(one)
        + f"\nThe largest clean total latency × speed: {span} (the paper's point that spatial, not temporal, "
        "belatedness matters). Pipelined decisions (20 Hz kept, only latency grows):\n\n"
        + _sweep_table(piped)
        + "\nThe predictive teacher (forward-simulates its commands in flight), one frame at a time:\n\n"
        + _sweep_table(pred)
    )


def compute_block() -> str:
    draws = ComputeTimes(0)
    ms = np.array([draws.draw(PAPER_MEAN_S) for _ in range(200_000)]) * 1e3
    rows = [
        ["mean", f"{ms.mean():.2f} ms", f"{PAPER_MEAN_S * 1e3:.0f} ms"],
        ["median", f"{np.median(ms):.2f} ms", "-"],
        ["99th percentile", f"{np.percentile(ms, 99):.2f} ms", f"{PAPER_P99_S * 1e3:.0f} ms"],
        [
            "0.1th / 99.9th percentile",
            f"{np.percentile(ms, 0.1):.1f} / {np.percentile(ms, 99.9):.1f} ms",
            "-",
        ],
    ]
    return table(["compute time (200,000 draws, seed 0)", "measured", "the paper (calibrated)"], rows)


def frame_age_block() -> str:
    ages: list[float] = []
    lat: list[float] = []

    def watch(record: StepRecord) -> None:
        ages.append(record.frame_age_s * 1e3)
        lat.append(record.latency_s * 1e3)

    rows = []
    for label, delay in (
        ("one frame at a time, no added delay", DelayConfig(compute="nominal")),
        ("one frame at a time, +100 ms", DelayConfig(compute="nominal", artificial_delay_s=0.1)),
        ("pipelined, +100 ms", DelayConfig(compute="nominal", artificial_delay_s=0.1, pipelined=True)),
    ):
        ages.clear()
        lat.clear()
        drive_laps(2, config=SimConfig(), plan="fast", delay=delay, on_frame=watch)
        a = np.array(ages)
        rows.append(
            [
                label,
                f"{a.mean():.1f} ms",
                f"{np.percentile(a, 5):.1f} / {np.percentile(a, 95):.1f} ms",
                f"{a.max():.1f} ms",
                f"{np.median(lat):.1f} ms",
            ]
        )
    return table(
        [
            "drive loop (fast teacher, 2 laps, lab variance)",
            "frame age mean",
            "p5 / p95",
            "max",
            "capture → apply p50 (+30 ms transport)",
        ],
        rows,
    )


def frame_msd_block() -> str:
    from drivelab.sim.frame_stats import frame_msd

    slow, fast = frame_msd("slow", seeds=MSD_SEEDS), frame_msd("fast", seeds=MSD_SEEDS)
    ratio = fast / slow
    rows = [
        ["slow", f"{slow:.1f}", f"{PAPER_MSD['slow']}"],
        ["fast", f"{fast:.1f}", f"{PAPER_MSD['fast']}"],
        ["fast / slow", f"{ratio:.2f}", f"{PAPER_MSD['fast'] / PAPER_MSD['slow']:.2f}"],
    ]
    return table(["teacher", "consecutive-frame MSD (calibrated)", "the paper"], rows)


def convergence_block() -> str:
    rows_by: dict[str, dict[float, characterize.ConvergenceRow]] = {}
    for row in characterize.dt_convergence():
        rows_by.setdefault(row.setting, {})[row.dt_s] = row
    rows = []
    for setting, by_dt in rows_by.items():
        a, b = by_dt[0.005], by_dt[0.001]
        rel = abs(a.lap_time_s - b.lap_time_s) / b.lap_time_s
        rows.append(
            [setting, f"{a.lap_time_s:.3f} / {b.lap_time_s:.3f} s", f"{rel:.2%}", f"{a.hits} / {b.hits}"]
        )
    return table(["setting (6 laps, seed 0)", "lap time, 5 ms / 1 ms step", "difference", "wall hits"], rows)


def speed_block() -> str:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "sim.py"), "--quick"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    figures = json.loads(proc.stdout.strip().splitlines()[-1])
    keep = [(k, v) for k, v in figures.items() if isinstance(v, int | float)]
    return (
        table(
            ["`benchmarks/sim.py --quick` (one core, this machine)", "value"],
            [[f"`{k}`", f"{v:g}"] for k, v in keep],
        )
        + "\nMeasured when this page was generated; the machine is shared, so expect ±30 % between runs.\n"
    )


def pictures_block() -> str:
    """Camera contact sheet and driven paths through `drivelab sim preview` (seed 0, the default world)."""
    import shutil
    import tempfile

    from drivelab.sim import cli as sim_cli

    def drivelab(argv: list[str]) -> int:  # `drivelab sim ...`, without the whole command line
        parser = argparse.ArgumentParser(prog="drivelab")
        sim_cli.add_commands(parser.add_subparsers(dest="command"))
        args = parser.parse_args(argv)
        return int(args.func(args))

    runs = [
        ("sim", ["--speed", "expert"], ["frames", "path"]),
        ("sim-delay100", ["--speed", "fast", "--delay-ms", "100"], ["path"]),
        ("sim-delay100-predictive", ["--speed", "fast", "--delay-ms", "100", "--predictive"], ["path"]),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for prefix, flags, keep in runs:
            with contextlib.redirect_stdout(io.StringIO()):  # its JSON summary: not for this page
                code = drivelab(["sim", "preview", "--out", tmp, "--prefix", prefix, "--json", *flags])
            if code != 0:
                raise RuntimeError(f"drivelab sim preview {' '.join(flags)} failed")
            for what in keep:
                shutil.copyfile(Path(tmp) / f"{prefix}-{what}.png", IMG / f"{prefix}-{what}.png")
    return (
        "![camera frames, expert teacher](img/sim-frames.png)\n\n"
        "![top-down path, expert teacher](img/sim-path.png)\n\n"
        "Fast teacher with 100 ms added delay, one frame at a time, plain (left: the path weaves, wall hits "
        "are marked with an X) and predictive (right):\n\n"
        "![plain teacher, 100 ms](img/sim-delay100-path.png) "
        "![predictive teacher, 100 ms](img/sim-delay100-predictive-path.png)\n"
    )


GENERATORS: dict[str, Generator] = {
    "params": params_block,
    "variance": variance_block,
    "regimes": regimes_block,
    "capability": capability_block,
    "steering": steering_block,
    "turn-shift": turn_shift_block,
    "sweep": sweep_block,
    "compute": compute_block,
    "frame-age": frame_age_block,
    "frame-msd": frame_msd_block,
    "convergence": convergence_block,
    "speed": speed_block,
    "pictures": pictures_block,
}
CHEAP = frozenset({"params", "variance"})  # from the code alone: checked on every CI run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", help="comma-separated block names (default: all)")
    parser.add_argument("--check", action="store_true", help="exit 1 if the cheap blocks are stale")
    parser.add_argument("--list", action="store_true", help="list the blocks")
    args = parser.parse_args(argv)
    if args.list:
        for name in GENERATORS:
            print(name + ("  (cheap: checked in CI)" if name in CHEAP else ""))
        return 0
    text = DOC.read_text(encoding="utf-8")
    if args.check:
        old = stale(text, GENERATORS, only=set(CHEAP))
        if old:
            print(f"docs/sim.md is stale in: {', '.join(old)} (run make sim-docs)", file=sys.stderr)
            return 1
        return 0
    only = set(args.only.split(",")) if args.only else None
    t0 = time.monotonic()
    names = [n for n in GENERATORS if only is None or n in only]
    done = [0]

    def progress(name: str) -> None:
        done[0] += 1
        print(f"[{done[0]}/{len(names)}] {name} ({time.monotonic() - t0:.0f} s)", file=sys.stderr, flush=True)

    IMG.mkdir(parents=True, exist_ok=True)
    DOC.write_text(fill(text, GENERATORS, only=only, on_block=progress), encoding="utf-8")
    print(f"wrote {DOC.relative_to(ROOT)} in {time.monotonic() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
