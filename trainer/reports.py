"""Result tables (Markdown, CSV, JSON) and PNG plots (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Table:
    """A titled table of rows (dicts keyed by column)."""

    title: str
    columns: list[str]
    rows: list[dict[str, Any]]

    def _cell(self, v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
        return "" if v is None else str(v)

    def to_markdown(self) -> str:
        head = "| " + " | ".join(self.columns) + " |"
        rule = "|" + "|".join("---" for _ in self.columns) + "|"
        body = ["| " + " | ".join(self._cell(r.get(c)) for c in self.columns) + " |" for r in self.rows]
        return "\n".join([f"**{self.title}**", "", head, rule, *body]) + "\n"

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.columns, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        w.writerows(self.rows)
        return buf.getvalue()

    def to_json(self) -> dict[str, Any]:
        return {"title": self.title, "columns": self.columns, "rows": self.rows}


def write_table(out_dir: str | Path, stem: str, table: Table) -> list[Path]:
    """Write stem.md, stem.csv and stem.json into out_dir; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.md", out / f"{stem}.csv", out / f"{stem}.json"]
    paths[0].write_text(table.to_markdown(), encoding="utf-8")
    paths[1].write_text(table.to_csv(), encoding="utf-8")
    paths[2].write_text(json.dumps(table.to_json(), indent=2) + "\n", encoding="utf-8")
    return paths


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_learning_curves(path: str | Path, curves: dict[str, Any]) -> Path:
    """Training and validation loss per epoch."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.plot(curves["epoch"], curves["train_loss"], marker="o", label="train")
    if any(v is not None for v in curves["val_loss"]):  # split all has no validation curve
        ax.plot(curves["epoch"], curves["val_loss"], marker="o", label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def plot_bars(
    path: str | Path, table: Table, label_columns: list[str], value_column: str, ylabel: str
) -> Path:
    """One bar per row, labelled by label_columns."""
    plt = _pyplot()
    rows = [r for r in table.rows if isinstance(r.get(value_column), (int, float))]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.8 * len(rows)), 3.5), dpi=100)
    ax.bar(range(len(rows)), [r[value_column] for r in rows])
    ax.set_xticks(
        range(len(rows)), ["\n".join(str(r.get(c, "")) for c in label_columns) for r in rows], fontsize=7
    )
    ax.set_ylabel(ylabel)
    ax.set_title(table.title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def plot_distance_histograms(path: str | Path, panels: list[tuple[str, np.ndarray, np.ndarray]]) -> Path:
    """One panel per (title, same-speed distances, novel-speed distances)."""
    plt = _pyplot()
    cols = min(3, max(1, len(panels)))
    nrows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 3 * nrows), dpi=90, squeeze=False)
    for ax, (title, same, novel) in zip(axes.flat, panels, strict=False):
        bins = np.histogram_bin_edges(np.concatenate([same, novel]), bins=30)
        ax.hist(same, bins=bins, alpha=0.6, density=True, label="same speed")
        ax.hist(novel, bins=bins, alpha=0.6, density=True, label="novel speed")
        ax.set_title(title, fontsize=8)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
