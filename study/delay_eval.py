"""The delay study's own step functions (`study.delay` builds the graph; study/steps.py has the shared ones).

`search_cell`    one cell of Tables 6-7: `study.steps.search` (the fastest-safe-lap search of a model at
                 one computation time and decision mode). When it gives ∞ (its first pace already regular
                 with no clean lap, or a final run with none), the cell is probed so that a ∞ is never an
                 artifact of where the search started: first each faster start up to the limit (a search
                 from there, which ends at once if that pace is regular too), then each slower pace down to
                 `floor` (one-value searches, fastest first); the first probe with a safe pace gives the
                 cell's lap. So ∞ means "no clean lap at any pace of the range". Result: ``search`` (the
                 first SearchResult) and ``probes`` (the probes' SearchResults, in the order driven).
`offpolicy`      one label-shifted model's MAE on the separate test set, its labels shifted as the model's
                 were (rebuilt from the dependency folders, never from paths in a card), beside the MAE of
                 two reference predictors on the same samples: the training labels' mean, and the present
                 steering (the label recorded with the frame: what an unshifted model aims at). Also the
                 validation MAE and split sizes from the model's card.
`teacher_turns`  the simulator's expert per turn (`drivelab.sim.characterize.turn_shift`, fast regime against
                 expert regime): peak steering and where it turns in — the one-speed study's task, per turn.

Pure functions of their params and dependencies (seeded); bump STEP_VERSION when one changes its numbers.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import numpy as np

STEP_VERSION = "2"


def probe_values(start: float, step: float, floor: float) -> list[float]:
    """The paces a cell probes below its start, fastest first: start − step, start − 2·step, ... down to the
    floor (the floor itself last, when the steps do not land on it)."""
    out: list[float] = []
    k = 1
    while (v := round(start - k * step, 9)) >= floor - 1e-9:
        out.append(v)
        k += 1
    if floor < start and (not out or out[-1] > floor + 1e-9):
        out.append(round(floor, 9))
    return out


def raise_values(start: float, step: float, limit: float) -> list[float]:
    """The paces a cell probes above its start, slowest first: start + step, ... up to the limit."""
    out: list[float] = []
    k = 1
    while (v := round(start + k * step, 9)) <= limit + 1e-9:
        out.append(v)
        k += 1
    return out


def search_cell(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """The fastest-safe-lap search of one cell; when it gives ∞, probes above and below its start (module
    docstring)."""
    from study.steps import search

    spec = params["spec"]
    work = out / "work"
    work.mkdir(parents=True, exist_ok=True)

    def run(**changes: float) -> dict[str, Any]:
        return search({"spec": {**spec, **changes}}, deps, work)["search"]  # type: ignore[no-any-return]

    first = run()
    probes: list[dict[str, Any]] = []
    if first["fastest_safe_lap_s"] is None:
        start, step = float(spec["start"]), float(spec["step"])
        limit = float(spec["limit"]) if spec.get("limit") is not None else 1.0
        # ∞ at the start. A future-label model turns in early by a distance, whatever the pace, and may
        # drive only where pace × delay takes that distance up: first raise the pace as the search does,
        # one start at a time (a start that is regular with no clean lap ends its search at once; one that
        # is not goes on raising to its own fastest safe pace, and that is the cell's).
        for v in raise_values(start, step, limit):
            probe = run(start=v)
            probes.append(probe)
            if probe["fastest_safe_lap_s"] is not None:
                break
        else:
            # Then slower paces, fastest first, each a one-value search (its laps_per_step laps, then its
            # final run unless regular with no clean lap), down to the floor: the first safe one is the cell's
            # (where safety falls with pace, the pace a search raised from the floor would choose).
            for v in probe_values(start, step, float(params["floor"])):
                probe = run(start=v, limit=v)
                probes.append(probe)
                if probe["fastest_safe_lap_s"] is not None:
                    break
    shutil.rmtree(work, ignore_errors=True)
    return {"search": first, "probes": probes}


def offpolicy(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """One model's MAE on the test set with its own label shift, beside two reference predictors."""
    import torch

    from study.steps import open_data
    from trainer.datasets import DatasetConfig, build_dataset
    from trainer.evaluation import absolute_errors, predictions
    from trainer.runs import load_run

    threads = int(params.get("threads", 1))
    torch.set_num_threads(threads)
    config = DatasetConfig(**params["dataset"])
    card, model = load_run(deps["model"].path / "model")
    sources = open_data(deps, [("test", "test_clean")])
    try:
        ds = build_dataset(sources, config, threads=threads)
        steering = np.concatenate([np.asarray(rs.steering, dtype=np.float64) for rs in sources])
    finally:
        for rs in sources:
            rs.close()
    idx = np.arange(len(ds), dtype=np.int64)
    errors = absolute_errors(predictions(model, ds, idx), ds, idx)
    labels = ds.labels.double().numpy()
    train_mean = float(card["data"]["stats"]["label_mean"])
    # the steering recorded with the (last) frame, at the labels' precision (float32)
    present = steering[ds.index.frame_records[:, -1]].astype(np.float32).astype(np.float64)
    metrics = card["metrics"]
    split = card["split"]
    return {
        "label_shift_ms": config.label_shift_ms,
        "model_id": card["model_id"],
        "test_samples": len(ds),
        "test_mae": float(errors.mean()),
        "test_mae_sd": float(errors.std(ddof=1)) if len(errors) > 1 else None,
        "test_mae_mean_baseline": float(np.abs(labels - train_mean).mean()),
        "test_mae_present_steering": float(np.abs(labels - present).mean()),
        "test_label_abs_mean": float(np.abs(labels).mean()),
        "train_label_mean": train_mean,
        "val_mae": metrics.get("val_mae"),
        "val_mae_mean_baseline": metrics.get("val_mae_mean_baseline"),
        "train_samples": split.get("train_samples"),
        "val_samples": split.get("val_samples"),
        "best_epoch": metrics.get("best_epoch"),
        "epochs_run": metrics.get("epochs_run"),
        "train_samples_per_s": metrics.get("train_samples_per_s"),
    }


def teacher_turns(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    """The expert's per-turn peak steering and turn-in point, against the fast regime's (module docstring)."""
    from car_agent.drive import DelayConfig
    from drivelab.sim.characterize import turn_shift

    delay = DelayConfig(compute="nominal", nominal_compute_s=float(params["compute_ms"]) / 1000.0)
    turns = turn_shift(
        params["reference"], params["speed"], track=params["track"], seed=int(params["seed"]), delay=delay
    )
    rows = []
    for t in turns:
        d = dataclasses.asdict(t)
        rows.append(
            {
                "turn": d["turn"],
                "direction": d["direction"],
                "start_s": d["start_s"],
                "peak_reference_deg": d["peak_slow_deg"],
                "peak_deg": d["peak_fast_deg"],
                "onset_reference_s": d["onset_slow_s"],
                "onset_s": d["onset_fast_s"],
                "earlier_cm": d["earlier_cm"],
            }
        )
    return {"reference": params["reference"], "speed": params["speed"], "turns": rows}
