"""benchmarks/train.py: naive and optimised runs interleave (ABAB...), the speed-up is the median pair
ratio, the JSON keeps its keys and says whether the CPU has native bf16. The loops are faked: the protocol."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[3] / "benchmarks" / "train.py"


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_train", BENCH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_runs_interleave_and_the_speedup_is_the_median_pair_ratio(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    bench = _bench()
    calls: list[str] = []
    fast = iter([999.0, 300.0, 100.0, 300.0, 300.0, 300.0])  # first: the warm-up, never reported
    slow = iter([1.0, 100.0, 100.0, 50.0, 100.0, 100.0])

    def optimised(*_a: Any, **_k: Any) -> tuple[float, str]:
        calls.append("A")
        return next(fast), "bf16"

    def naive(*_a: Any, **_k: Any) -> float:
        calls.append("B")
        return next(slow)

    monkeypatch.setattr(bench, "synthetic_frames", lambda n: [b""] * n)
    monkeypatch.setattr(bench, "build_dataset", lambda *a, **k: None)
    monkeypatch.setattr(bench, "optimised_rate", optimised)
    monkeypatch.setattr(bench, "naive_rate", naive)
    monkeypatch.setattr(bench, "inference_ms", lambda runs: (0.5, 1.0))
    monkeypatch.setattr(sys, "argv", ["train.py", "--quick"])
    bench.main()
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    pairs = len(calls) // 2 - 1
    assert pairs >= 3 and calls == ["A", "B"] * (pairs + 1)  # warm-up pair, then ABAB...
    ratios = [3.0, 1.0, 6.0, 3.0, 3.0]  # the fakes' pairs after the warm-up
    assert figures["speedup_vs_naive"] == pytest.approx(np.median(ratios[:pairs]), abs=0.01)
    assert figures["speedup_pairs"] == pytest.approx(ratios[:pairs], abs=0.01)
    assert {"samples_per_s", "naive_samples_per_s", "onnx_ms_per_frame", "torch_ms_per_frame"} <= set(figures)
    assert isinstance(figures["bf16_native"], bool) and figures["precision"] == "bf16"


def test_bf16_native_follows_the_cpu_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    bench = _bench()
    monkeypatch.setattr(bench, "bf16_supported", lambda device: True)
    for flags, native in ((["amx_bf16", "avx512_bf16"], True), ([], False), (None, True)):
        monkeypatch.setattr(bench, "cpu_bf16_flags", lambda flags=flags: flags)
        assert bench.bf16_native() is native
    monkeypatch.setattr(bench, "bf16_supported", lambda device: False)
    assert bench.bf16_native() is False
    found = bench.cpu_bf16_flags()
    assert found is None or set(found) <= {"amx_bf16", "avx512_bf16"}
