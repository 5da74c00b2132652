"""A training run end to end: sources -> dataset -> split -> model -> training -> run folder.

A run folder is a model artifact (``card.json`` and ``model.onnx``, written through `drivelab.core.artifact`)
plus ``weights.pt`` (architecture, input shape and the best state dict); ``model.onnx`` is checked
against PyTorch within 1e-4 before the card is written. `train_run` can also append machine-readable
progress lines to a JSONL file, one JSON object per line with an ``event`` of ``start``, ``epoch``,
``done`` or ``error`` (docs/trainer.md).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import torch
from torch import nn

from drivelab.core import artifact
from drivelab.core.artifact import CARD_FILE, CARD_FORMAT, ONNX_FILE, read_artifact, sha256_file, write_card
from trainer.datasets import DatasetConfig, FrameDataset, build_dataset
from trainer.errors import RunError, TrainerError
from trainer.export import INPUT_NAME, OUTPUT_NAME, export_onnx, onnx_max_difference
from trainer.models import build_model, count_parameters
from trainer.sources import LabelField, RecordSet, open_source
from trainer.splits import Split, SplitConfig, make_split
from trainer.training import TrainConfig, evaluate_loss, train

WEIGHTS_FILE = "weights.pt"  # a trainer-side extra of the run folder; the car never reads it


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines a run; dumped into its card."""

    data: tuple[str, ...]  # session or tub folders, in time order
    architecture: str = "linear"
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    label_field: LabelField = "steering"
    speed: str | None = None  # speed label of the training data (e.g. "slow"), for the off-policy tables
    name: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "data": list(self.data),
            "architecture": self.architecture,
            "dataset": self.dataset.to_json(),
            "split": asdict(self.split),
            "train": self.train.to_json(),
            "label_field": self.label_field,
            "speed": self.speed,
            "name": self.name,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RunSpec:
        """Inverse of to_json (the `config` of a card)."""
        ds = {k: v for k, v in d["dataset"].items() if k != "label_shift_ms"}
        return cls(
            data=tuple(d["data"]),
            architecture=d["architecture"],
            dataset=DatasetConfig(**ds),
            split=SplitConfig(**d["split"]),
            train=TrainConfig(**d["train"]),
            label_field=d.get("label_field", "steering"),
            speed=d.get("speed"),
            name=d.get("name"),
        )


class ProgressLog:
    """Appends one JSON object per line and flushes it, so another process can tail the file."""

    def __init__(self, path: str | Path | None) -> None:
        self._f: IO[str] | None = open(path, "a", encoding="utf-8") if path else None  # noqa: SIM115

    def write(self, event: str, **fields: Any) -> None:
        if self._f is not None:
            self._f.write(json.dumps({"event": event, "time": time.time(), **fields}) + "\n")
            self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def open_sources(spec: RunSpec) -> list[RecordSet]:
    return [open_source(p, spec.label_field) for p in spec.data]


def prepare_data(spec: RunSpec, sources: Sequence[RecordSet]) -> tuple[FrameDataset, Split]:
    """The run's dataset and split (deterministic given the spec)."""
    ds = build_dataset(sources, spec.dataset, threads=spec.train.threads or 2)
    return ds, make_split(ds.index.spans, spec.split)


def mean_baseline_mae(ds: FrameDataset, split: Split) -> tuple[float, float]:
    """(training label mean, validation MAE of always predicting it): the bar a model has to clear."""
    train_mean = float(ds.labels[torch.from_numpy(split.train)].double().mean())
    val = ds.labels[torch.from_numpy(split.val)].double()
    return train_mean, float((val - train_mean).abs().mean())


def _input_card(ds: FrameDataset, spec: RunSpec) -> dict[str, Any]:
    h, w = ds.frames.shape[1:3]
    multi = spec.dataset.frames > 1
    return {
        "name": INPUT_NAME,
        "dtype": "float32",
        "layout": "NFHWC" if multi else "NHWC",
        "shape": [None, *ds.input_shape],
        "height": int(h),
        "width": int(w),
        "source_height": int(h) + spec.dataset.crop_top,
        "crop_top": spec.dataset.crop_top,
        "frames": spec.dataset.frames,
        "frame_order": "oldest first, newest last",
        "frame_step": spec.dataset.skip,
        "channel_order": "RGB",
        "scaling": "x / 255 (range [0, 1])",
    }


def train_run(
    spec: RunSpec,
    run_dir: str | Path,
    *,
    sources: Sequence[RecordSet] | None = None,
    progress: bool = True,
    progress_jsonl: str | Path | None = None,
) -> dict[str, Any]:
    """Train one model into `run_dir` (created; must not hold a card); returns the card."""
    out = Path(run_dir)
    if (out / CARD_FILE).exists():
        raise RunError(f"{out} already holds a run")
    log = ProgressLog(progress_jsonl)
    opened = sources is None
    srcs = list(open_sources(spec) if sources is None else sources)
    try:
        t0 = time.perf_counter()
        ds, split = prepare_data(spec, srcs)
        log.write(
            "start",
            run_dir=str(out),
            train_samples=len(split.train),
            val_samples=len(split.val),
            max_epochs=spec.train.max_epochs,
            decode_s=time.perf_counter() - t0,
        )
        torch.manual_seed(spec.train.seed)
        model = build_model(spec.architecture, ds.input_shape)
        result = train(
            model,
            ds,
            split.train,
            split.val,
            spec.train,
            on_epoch=lambda e: log.write("epoch", **e),
            progress=progress,
        )
        device = torch.device(result.device)
        val_mse: float | None = None
        val_mae: float | None = None
        baseline: float | None = None
        warnings: list[str] = []
        if len(split.val):
            val_mse, val_mae = evaluate_loss(
                result.model, ds, split.val, batch_size=256, device=device, precision="fp32"
            )
            train_mean, baseline = mean_baseline_mae(ds, split)
            if not val_mae < baseline:
                warnings.append(
                    f"validation MAE {val_mae:.4f} is no better than always predicting the training mean "
                    f"({train_mean:+.4f}), whose validation MAE is {baseline:.4f}: this model has not learnt "
                    "to steer from images"
                )
        card = _finish_run(
            spec,
            out,
            ds,
            split,
            srcs,
            result.model,
            {
                "best_epoch": result.best_epoch,
                "epochs_run": len(result.epochs),
                "stopped_early": result.stopped_early,
                "best_val_loss": result.best_val_loss if result.validated else None,
                "validation": "held-out fold"
                if result.validated
                else "none (split all: every sample trains)",
                "val_mse": val_mse,
                "val_mae": val_mae,
                "val_mae_mean_baseline": baseline,
                "beats_mean_baseline": None if baseline is None or val_mae is None else val_mae < baseline,
                "batchnorm_stats_samples": result.batchnorm_samples,
                "train_samples_per_s": result.samples_per_s,
                "precision": result.precision,
                "device": result.device,
            },
            result.curves(),
            warnings,
        )
        log.write("done", run_dir=str(out), model_id=card["model_id"], **card["metrics"])
        return card
    except TrainerError as exc:
        log.write("error", message=str(exc))
        raise
    finally:
        log.close()
        if opened:
            for rs in srcs:
                rs.close()


def _finish_run(
    spec: RunSpec,
    out: Path,
    ds: FrameDataset,
    split: Split,
    srcs: Sequence[RecordSet],
    model: nn.Module,
    metrics: dict[str, Any],
    curves: dict[str, Any],
    warnings: list[str],
) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    model = model.to("cpu", memory_format=torch.contiguous_format).float().eval()  # type: ignore[call-overload]
    weights = {
        "architecture": spec.architecture,
        "input_shape": list(ds.input_shape),
        "state_dict": model.state_dict(),
    }
    torch.save(weights, out / WEIGHTS_FILE)
    export_onnx(model, ds.input_shape, out / ONNX_FILE)
    probe = ds.inputs(torch.from_numpy((split.val if len(split.val) else split.train)[:8]))
    metrics["onnx_max_abs_diff"] = onnx_max_difference(out / ONNX_FILE, model, probe)
    now = datetime.now(UTC)
    onnx_sha = sha256_file(out / ONNX_FILE)
    card = {
        "format": CARD_FORMAT,
        "model_id": f"{spec.name or spec.architecture}-{now:%Y%m%dT%H%M%S}-{onnx_sha[:8]}",
        "name": spec.name,
        "architecture": spec.architecture,
        "parameters": count_parameters(model),
        "input": _input_card(ds, spec),
        "output": {"name": OUTPUT_NAME, "shape": [None, 1], "channels": ["steering"]},
        "label_shift_ms": spec.dataset.label_shift_ms,
        "label_shift_records": spec.dataset.label_shift,
        "speed": spec.speed,
        "training_data_ids": [rs.source_id for rs in srcs],
        "data": {"sources": [rs.describe() for rs in srcs], "stats": ds.stats()},
        "split": split.to_json(),
        "seed": spec.train.seed,
        "config": spec.to_json(),
        "metrics": metrics,
        "warnings": warnings,
        "curves": curves,
        "created_at": now.isoformat(),
        "onnx": {"file": ONNX_FILE, "sha256": onnx_sha, "opset": 17},
        "weights": {"file": WEIGHTS_FILE, "sha256": sha256_file(out / WEIGHTS_FILE)},
        "software": {"torch": torch.__version__},
    }
    try:
        write_card(out, card)
    except artifact.ArtifactError as exc:  # a card this module built must satisfy the contract
        raise RunError(f"{out}: {exc}") from exc
    _plot_curves(out / "curves.png", curves)
    return card


def _plot_curves(path: Path, curves: dict[str, Any]) -> None:
    from trainer.reports import plot_learning_curves

    plot_learning_curves(path, curves)


def load_run(run_dir: str | Path) -> tuple[dict[str, Any], nn.Module]:
    """(card, model with the best weights, eval mode) of a run folder; checks both sha256 sums."""
    try:
        card = read_artifact(run_dir).card.raw
    except artifact.ArtifactError as exc:
        raise RunError(str(exc)) from exc
    wpath = Path(run_dir) / WEIGHTS_FILE
    if sha256_file(wpath) != card.get("weights", {}).get("sha256"):
        raise RunError(f"{wpath} does not match the sha256 in card.json")
    weights = torch.load(wpath, map_location="cpu", weights_only=True)
    model = build_model(weights["architecture"], tuple(weights["input_shape"]))
    model.load_state_dict(weights["state_dict"])
    return card, model.eval()
