"""Training runs on the donkeycar fixture: artifacts onnxruntime runs and that match PyTorch, early stopping,
progress lines, and the evaluate / ood commands end to end."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from drivelab.core.artifact import read_artifact, sha256_file
from tests.unit.trainer.trainer_synthetic import FIXTURE_TUB, self_labelled
from trainer.datasets import DatasetConfig, build_dataset
from trainer.errors import EvaluationError
from trainer.export import onnx_session
from trainer.runs import RunSpec, load_run, open_sources, prepare_data, train_run
from trainer.sources import open_source
from trainer.splits import SplitConfig, make_split
from trainer.training import TrainConfig
from trainer.tub import TubLayout, TubRow, read_tub, write_tub


def _spec(**kw: object) -> RunSpec:
    base: dict[str, object] = {
        "data": (str(FIXTURE_TUB),),
        "split": SplitConfig(kind="blocks", fold=1),
        "train": TrainConfig(max_epochs=2, batch_size=16, threads=2),
    }
    base.update(kw)
    return RunSpec(**base)  # type: ignore[arg-type]


@pytest.mark.slow
def test_two_epoch_run_writes_an_artifact_onnxruntime_matches(tmp_path: Path) -> None:
    progress = tmp_path / "progress.jsonl"
    card = train_run(_spec(speed="slow"), tmp_path / "run", progress=False, progress_jsonl=progress)
    run = tmp_path / "run"
    assert {p.name for p in run.iterdir()} >= {"card.json", "model.onnx", "weights.pt", "curves.png"}
    art = read_artifact(run)
    assert art.onnx == (run / "model.onnx").read_bytes()
    assert (
        art.card.raw == card
        and art.card.model_id == card["model_id"]
        and card["onnx"]["sha256"] == sha256_file(run / "model.onnx")
    )
    assert (
        card["input"]["height"] == 120 and card["input"]["layout"] == "NHWC" and card["parameters"] == 816_977
    )
    assert card["split"]["kind"] == "blocks" and card["split"]["seed"] == 0 and card["training_data_ids"]
    assert len(card["curves"]["val_loss"]) == 2 and card["metrics"]["onnx_max_abs_diff"] <= 1e-4
    # onnxruntime on real frames of the validation fold, against the restored PyTorch model
    spec = _spec(speed="slow")
    sources = open_sources(spec)
    ds, split = prepare_data(spec, sources)
    x = ds.inputs(torch.from_numpy(split.val))
    _, model = load_run(run)
    with torch.no_grad():
        want = model(x).numpy()
    got = onnx_session(run / "model.onnx").run(["steering"], {"image": x.numpy()})[0]  # type: ignore[attr-defined]
    assert np.abs(got - want).max() <= 1e-4
    events = [json.loads(line)["event"] for line in progress.read_text().splitlines()]
    assert events == ["start", "epoch", "epoch", "done"]


def test_early_stopping_triggers_and_keeps_the_best_epoch(tmp_path: Path) -> None:
    # lr = 0: the validation loss can never improve after epoch 1, so training stops after 1 + patience epochs
    spec = _spec(train=TrainConfig(max_epochs=20, patience=3, learning_rate=0.0, batch_size=16, threads=2))
    card = train_run(spec, tmp_path / "run", progress=False)
    assert card["metrics"]["stopped_early"] and card["metrics"]["epochs_run"] == 4
    assert card["metrics"]["best_epoch"] == 1


@pytest.mark.slow
def test_cross_validated_multi_frame_groups_evaluate_and_ood(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import argparse

    from trainer.cli import add_commands

    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers())
    common = ["--arch", "conv3d", "--crop-top", "60", "--fold", "all", "--n-folds", "2", "--n-periods", "1"]
    common += ["--epochs", "2", "--batch-size", "16"]
    common += ["--no-progress", "--json", "--out", str(tmp_path / "runs")]
    # the mechanics, on the one small real tub under two speed labels: a copy is another recording to the
    # trainer, so neither group is scored on the recording it was trained on
    other = tmp_path / "fast-tub"
    shutil.copytree(FIXTURE_TUB, other)
    for speed, tub in (("slow", FIXTURE_TUB), ("fast", other)):
        args = parser.parse_args(["train", str(tub), "--speed", speed, *common])
        assert args.func(args) == 0
        runs = json.loads(capsys.readouterr().out)["runs"]
        assert len(runs) == 2
    groups = [str(tmp_path / "runs" / "slow-conv3d"), str(tmp_path / "runs" / "fast-conv3d")]
    data = ["--data", f"slow={FIXTURE_TUB}", "--data", f"fast={other}"]
    args = parser.parse_args(["evaluate", *groups, *data, "--out", str(tmp_path / "eval"), "--json"])
    assert args.func(args) == 0
    table = json.loads(capsys.readouterr().out)
    assert [r["validation data speed"] for r in table["rows"]] == [
        "slow",
        "fast",
        "fast",
        "slow",
        "known",
        "novel",
    ]
    assert (tmp_path / "eval" / "offpolicy.md").is_file() and (tmp_path / "eval" / "offpolicy.png").is_file()
    # the old doc example: the slow models' own training tub as "novel" faster data is refused
    for cmd in ("evaluate", "ood"):
        args = parser.parse_args([cmd, groups[0], f"--data=fast={FIXTURE_TUB}", "--novel-skip", "2"])
        assert args.func(args) == 1
        assert "were used to train these models" in capsys.readouterr().err
    # synthetic faster novel data: every other frame of a slow recording these models never saw
    args = parser.parse_args(["evaluate", groups[0], f"--data=fast={other}", "--novel-skip", "2", "--json"])
    assert args.func(args) == 0
    skipped = json.loads(capsys.readouterr().out)["rows"][1]
    assert skipped["validation data speed"] == "fast" and skipped["novel_skip"] == 2
    assert 0 < skipped["samples"] < table["rows"][1]["samples"] * 0.6
    args = parser.parse_args(["ood", *groups, *data, "--out", str(tmp_path / "ood"), "--json"])
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["per_fold"]["rows"]) == 2 * 2 * 2 * 3  # groups x folds x metrics x points
    assert all(0.0 <= r["auroc"] <= 1.0 for r in out["per_fold"]["rows"])
    assert (tmp_path / "ood" / "ood_distances.png").is_file() and (
        tmp_path / "ood" / "ood_auroc.csv"
    ).is_file()


def test_novel_skip_keeps_every_nth_frame_of_the_novel_data() -> None:
    from trainer.datasets import DatasetConfig
    from trainer.errors import EvaluationError
    from trainer.evaluation import novel_config

    assert novel_config(DatasetConfig(frames=3, skip=1), 2).skip == 2
    assert novel_config(DatasetConfig(skip=2, crop_top=60), 2) == DatasetConfig(skip=4, crop_top=60)
    with pytest.raises(EvaluationError, match="novel_skip"):
        novel_config(DatasetConfig(), 0)


def _group(training: Path, tmp_path: Path) -> object:
    from trainer.evaluation import Group

    rs = open_source(training)
    spec = _spec(data=(str(training),), speed="slow")
    return Group("slow-linear", "linear", "slow", [], [spec], frozenset({rs.source_id}), frozenset({rs.path}))


def test_evaluate_refuses_novel_data_the_models_were_trained_on(tmp_path: Path) -> None:
    from trainer.evaluation import offpolicy_table, ood_study

    group = _group(FIXTURE_TUB, tmp_path)
    for skip in (1, 2):
        with pytest.raises(EvaluationError, match=r"tub:donkey-tub-v2 .* used to train these models"):
            offpolicy_table([group], {"fast": [str(FIXTURE_TUB)]}, novel_skip=skip)  # type: ignore[list-item]
    with pytest.raises(EvaluationError, match="used to train these models"):
        ood_study([group], {"fast": [str(FIXTURE_TUB)]}, novel_skip=2)  # type: ignore[list-item]
    # the same folder under another path, listed by path in the card, is refused too
    moved = tmp_path / "renamed"
    shutil.copytree(FIXTURE_TUB, moved)
    from trainer.evaluation import Group, check_novel_sources

    by_path = Group("g", "linear", "slow", [], [], frozenset(), frozenset({str(moved.resolve())}))
    with pytest.raises(EvaluationError):
        check_novel_sources(by_path, [open_source(moved)])
    check_novel_sources(group, [open_source(moved)])  # type: ignore[arg-type]  # another recording: fine


def test_mean_baseline_is_the_validation_mae_of_the_training_mean() -> None:
    from trainer.runs import mean_baseline_mae

    ds = build_dataset([self_labelled(50)], DatasetConfig())
    split = make_split(ds.index.spans, SplitConfig(kind="blocks", fold=4))
    labels = np.arange(50) / 1000.0
    mean = labels[split.train].mean()
    got_mean, got = mean_baseline_mae(ds, split)
    assert got_mean == pytest.approx(mean) and got == pytest.approx(np.abs(labels[split.val] - mean).mean())


def test_a_run_no_better_than_the_training_mean_is_flagged_in_card_and_cli(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import argparse

    from trainer.cli import add_commands

    # steering 0.6 +- 0.05 that the images do not explain, and a model that cannot learn (lr 0)
    tub = read_tub(FIXTURE_TUB)
    rows = [
        TubRow(
            r.session_id, r.timestamp_ms, {**r.values, "user/angle": 0.6 + 0.05 * math.sin(i)}, tub.jpeg(r)
        )
        for i, r in enumerate(tub.records)
    ]
    path = write_tub(tmp_path / "tub", rows, TubLayout(tub.inputs, tub.types, max_len=16))
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers())
    argv = ["train", str(path), "--lr", "0", "--epochs", "1", "--batch-size", "16", "--split", "random"]
    args = parser.parse_args([*argv, "--no-progress", "--out", str(tmp_path / "runs"), "--name", "flat"])
    assert args.func(args) == 0
    captured = capsys.readouterr()
    assert (
        "WARNING: validation MAE" in captured.out
        and "no better than always predicting the training mean" in (captured.out)
    )
    assert "warning: " in captured.err
    card = read_artifact(tmp_path / "runs" / "flat").card.raw
    metrics = card["metrics"]
    assert metrics["beats_mean_baseline"] is False and metrics["val_mae"] >= metrics["val_mae_mean_baseline"]
    assert 0 < metrics["val_mae_mean_baseline"] < 0.06 and len(card["warnings"]) == 1
