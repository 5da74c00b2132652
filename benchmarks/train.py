"""Training throughput at 120x160 vs a naive fp32 loop, and per-frame ONNX Runtime vs torch eager inference.

Optimised: frames decoded once into a uint8 cache, bf16 autocast + channels-last where the CPU supports it
(trainer.training.train). Naive: the same network and optimiser in fp32, contiguous NCHW, every JPEG
decoded again in every epoch. Both run here, in this process, on the same synthetic camera-like frames,
interleaved (optimised, naive, optimised, naive, ... after one untimed warm-up of each), so a change in
machine load moves both sides of a pair alike; `speedup_vs_naive` is the median of the per-pair ratios.
`bf16_native` says whether this CPU multiplies bf16 natively (AVX512-BF16 or AMX-BF16 in /proc/cpuinfo):
where it does, most of the speed-up is bf16 autocast.
Inference: one frame per call on one core, ONNX Runtime against torch eager. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from trainer.datasets import DatasetConfig, FrameDataset, build_dataset, decode_jpeg
from trainer.export import export_onnx, onnx_session
from trainer.models import DonkeyLinear
from trainer.sources import MemoryRecord, from_records
from trainer.training import TrainConfig, bf16_supported, train

BF16_FLAGS = ("avx512_bf16", "amx_bf16")  # /proc/cpuinfo flags of native bf16 arithmetic (x86)


def cpu_bf16_flags() -> list[str] | None:
    """The native-bf16 flags this CPU lists in /proc/cpuinfo ([] if none), or None where it is unreadable."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    flags = set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            flags.update(line.partition(":")[2].split())
    return sorted(f for f in BF16_FLAGS if f in flags)


def bf16_native() -> bool:
    """Native bf16 on this CPU: oneDNN bf16 support and (where /proc/cpuinfo says) an AVX512-BF16/AMX unit."""
    mkldnn = bf16_supported(torch.device("cpu"))
    flags = cpu_bf16_flags()
    return mkldnn and (flags is None or bool(flags))


def synthetic_frames(n: int, seed: int = 0) -> list[bytes]:
    """Camera-like 120x160 JPEGs: a moving floor gradient, lane-like stripes and noise (quality 90)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:120, 0:160].astype(np.float32)
    out = []
    for i in range(n):
        shift = 40 * np.sin(i / 15.0)
        img = np.stack([yy * 1.5, 80 + 60 * np.sin((xx + shift) / 9.0), 200 - yy], axis=-1)
        img += rng.normal(0, 12, img.shape)
        ok, buf = cv2.imencode(".jpg", np.clip(img, 0, 255).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        out.append(buf.tobytes())
    return out


def optimised_rate(ds: FrameDataset, epochs: int, count: int | None = None) -> tuple[float, str]:
    idx = np.arange(len(ds) if count is None else count)
    torch.manual_seed(0)
    cfg = TrainConfig(max_epochs=epochs, patience=epochs + 1)
    result = train(DonkeyLinear(), ds, idx, idx[:128], cfg, progress=False)
    return result.samples_per_s, result.precision


def naive_rate(jpegs: list[bytes], labels: np.ndarray, epochs: int, batch: int = 128) -> float:
    torch.manual_seed(0)
    model = DonkeyLinear()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    y_all = torch.from_numpy(labels.astype(np.float32)).unsqueeze(1)
    gen = torch.Generator().manual_seed(0)
    rates = []
    for _ in range(epochs):
        model.train()
        order = torch.randperm(len(jpegs), generator=gen)
        t0 = time.perf_counter()
        for start in range(0, len(order), batch):
            idx = order[start : start + batch]
            imgs = np.stack([decode_jpeg(jpegs[int(i)]) for i in idx])  # decoded again every epoch
            x = torch.from_numpy(imgs).permute(0, 3, 1, 2).contiguous().float() / 255.0  # (B, 3, H, W) NCHW
            loss = torch.nn.functional.mse_loss(model.head(model.features(x)), y_all[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        rates.append(len(order) / (time.perf_counter() - t0))
    return statistics.median(rates)


def inference_ms(runs: int) -> tuple[float, float]:
    """Median ms per frame (batch 1, one core): ONNX Runtime, torch eager."""
    torch.manual_seed(0)
    model = DonkeyLinear().eval()
    frame = torch.rand(1, 120, 160, 3)
    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(model, (120, 160, 3), Path(tmp) / "model.onnx")
        sess = onnx_session(path, threads=1)
        feed = {"image": frame.numpy()}
        for _ in range(20):
            sess.run(None, feed)  # type: ignore[attr-defined]
        onnx_t = []
        for _ in range(runs):
            t0 = time.perf_counter()
            sess.run(None, feed)  # type: ignore[attr-defined]
            onnx_t.append(time.perf_counter() - t0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch_t = []
    with torch.no_grad():
        for _ in range(20):
            model(frame)
        for _ in range(runs):
            t0 = time.perf_counter()
            model(frame)
            torch_t.append(time.perf_counter() - t0)
    torch.set_num_threads(threads)
    return 1000 * statistics.median(onnx_t), 1000 * statistics.median(torch_t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small run, under a minute")
    args = ap.parse_args()
    n, epochs, pairs, runs = (256, 1, 3, 200) if args.quick else (1024, 1, 5, 1000)
    jpegs = synthetic_frames(n)
    labels = np.sin(np.arange(n) / 15.0) * 0.5
    records = [MemoryRecord("s", i, i / 20, float(labels[i]), 0.3, False, j) for i, j in enumerate(jpegs)]
    ds = build_dataset([from_records("bench", records)], DatasetConfig())  # the cache, decoded once
    optimised_rate(ds, 1, count=128)  # one untimed step of each loop: oneDNN primitives, allocator
    naive_rate(jpegs[:128], labels[:128], 1)
    fast_rates, naive_rates, ratios = [], [], []
    precision = "fp32"
    for _ in range(pairs):  # ABAB...: each ratio compares two runs a few seconds apart
        rate, precision = optimised_rate(ds, epochs)
        fast_rates.append(rate)
        naive_rates.append(naive_rate(jpegs, labels, epochs))
        ratios.append(fast_rates[-1] / naive_rates[-1])
    fast, naive, speedup = (statistics.median(v) for v in (fast_rates, naive_rates, ratios))
    onnx_ms, torch_ms = inference_ms(runs)
    native, flags = bf16_native(), cpu_bf16_flags()
    print(
        f"training, 120x160, batch 128, {n} frames, {pairs} interleaved pairs of {epochs} epoch(s), "
        f"{torch.get_num_threads()} threads; native bf16: {native} ({', '.join(flags or []) or 'no flags'})"
    )
    print(f"  {'optimised (cache, ' + precision + ', channels-last)':<44} {fast:8.0f} samples/s (median run)")
    print(f"  {'naive fp32 (decode every epoch)':<44} {naive:8.0f} samples/s")
    spread = f"({min(ratios):.2f}-{max(ratios):.2f})"
    print(f"  {'speed-up (median of pair ratios)':<44} {speedup:8.2f} x  {spread}")
    print("inference, one frame, one core (median)")
    print(f"  {'ONNX Runtime':<44} {onnx_ms:8.3f} ms")
    print(f"  {'torch eager':<44} {torch_ms:8.3f} ms")
    figures = {
        "samples_per_s": round(fast, 1),
        "naive_samples_per_s": round(naive, 1),
        "speedup_vs_naive": round(speedup, 2),
        "onnx_ms_per_frame": round(onnx_ms, 3),
        "torch_ms_per_frame": round(torch_ms, 3),
        "speedup_pairs": [round(r, 2) for r in ratios],
        "precision": precision,
        "bf16_native": native,
        "bf16_cpu_flags": flags,
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
