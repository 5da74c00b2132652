"""A study's report: its tables beside the paper's, a line per finding of the paper, plots, all on disk.

A `Report` is built by the study (`study.speed.build_report`, `study.delay.build_report`) from its steps'
outputs; `write_report` writes it into one folder::

    README.md             every section: our table, the paper's beside it, the findings, the plots
    findings.json         the findings (claim, holds, detail)
    report.json           the whole report as data (tables as rows)
    config.json           the config it was made from
    tables/<name>.md|csv|json   each table (ours and the paper's: <name>.paper.*)
    plots/*.png           the plots

`console_text` is what `drivelab study` prints: the tables side by side with the paper's, then the findings.
A finding is judged from the numbers in the tables by a rule written beside it; one that does not hold is
reported as not holding, with the figures.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.reports import Table, write_table

REPORT_FILE = "README.md"


@dataclass(frozen=True)
class Finding:
    """One finding of the paper and whether it holds here: `holds` None when the data cannot say."""

    claim: str
    holds: bool | None
    detail: str

    @property
    def verdict(self) -> str:
        return {True: "holds", False: "does not hold", None: "undecided"}[self.holds]

    def line(self) -> str:
        return f"[{self.verdict}] {self.claim}: {self.detail}"

    def to_json(self) -> dict[str, Any]:
        return {"claim": self.claim, "holds": self.holds, "verdict": self.verdict, "detail": self.detail}


@dataclass(frozen=True)
class Section:
    """One of the paper's tables (or figures) reproduced: ours, the paper's, and what to read from them."""

    name: str  # file stem: "table3-offpolicy-mae"
    title: str
    ours: Table | None = None
    paper: Table | None = None
    text: str = ""  # Markdown: how it was measured, what differs from the paper's method
    plots: list[str] = field(default_factory=list)  # file names under plots/
    extra: list[tuple[str, Table]] = field(default_factory=list)  # (stem, table): detail tables


@dataclass
class Report:
    kind: str
    title: str
    sections: list[Section]
    findings: list[Finding]
    summary: str = ""  # Markdown paragraph at the top: data sizes, executor, wall time
    data: dict[str, Any] = field(default_factory=dict)  # anything else worth keeping as data


def _section_markdown(s: Section) -> str:
    parts = [f"## {s.title}", ""]
    if s.text:
        parts += [s.text.strip(), ""]
    if s.ours is not None:
        parts += ["Here:", "", s.ours.to_markdown()]
    if s.paper is not None:
        parts += ["The paper:", "", s.paper.to_markdown()]
    for _, t in s.extra:
        parts += [t.to_markdown()]
    for p in s.plots:
        parts += [f"![{p}](plots/{p})", ""]
    return "\n".join(parts)


def report_markdown(report: Report, config: dict[str, Any]) -> str:
    lines = [f"# {report.title}", ""]
    if report.summary:
        lines += [report.summary.strip(), ""]
    lines += ["## Findings of the paper, checked here", ""]
    lines += [f"- **{f.verdict}** — {f.claim}: {f.detail}" for f in report.findings] + [""]
    lines += [_section_markdown(s) for s in report.sections]
    lines += ["## Config", "", "```json", json.dumps(config, indent=1), "```", ""]
    return "\n".join(lines)


def write_report(report: Report, out_dir: str | Path, config: dict[str, Any]) -> Path:
    """Write the report folder (module docstring); returns its README.md."""
    out = Path(out_dir)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    (out / "plots").mkdir(parents=True, exist_ok=True)
    for s in report.sections:
        if s.ours is not None:
            write_table(out / "tables", s.name, s.ours)
        if s.paper is not None:
            write_table(out / "tables", f"{s.name}.paper", s.paper)
        for stem, t in s.extra:
            write_table(out / "tables", stem, t)
    (out / "config.json").write_text(json.dumps(config, indent=1) + "\n", encoding="utf-8")
    (out / "findings.json").write_text(
        json.dumps([f.to_json() for f in report.findings], indent=1) + "\n", encoding="utf-8"
    )
    data = {
        "kind": report.kind,
        "title": report.title,
        "summary": report.summary,
        "findings": [f.to_json() for f in report.findings],
        "sections": [
            {
                "name": s.name,
                "title": s.title,
                "ours": s.ours.to_json() if s.ours is not None else None,
                "paper": s.paper.to_json() if s.paper is not None else None,
                "plots": s.plots,
                "text": s.text,  # Markdown: how it was measured (the dashboard shows it beside the tables)
                "extra": [{"name": stem, **t.to_json()} for stem, t in s.extra],
            }
            for s in report.sections
        ],
        "data": report.data,
    }
    (out / "report.json").write_text(
        json.dumps(data, indent=1, allow_nan=False, default=str) + "\n", encoding="utf-8"
    )
    path = out / REPORT_FILE
    path.write_text(report_markdown(report, config), encoding="utf-8")
    return path


def console_text(report: Report) -> str:
    """The tables beside the paper's, then the findings: what `drivelab study` prints."""
    parts = [report.title, "=" * len(report.title), ""]
    for s in report.sections:
        if s.ours is None and s.paper is None:
            continue
        parts += [s.title, "-" * len(s.title)]
        left = _plain(s.ours) if s.ours is not None else []
        right = _plain(s.paper) if s.paper is not None else []
        width = max((len(x) for x in left), default=0)
        head_l, head_r = ("here", "the paper") if right else ("", "")
        if right:
            parts.append(f"{head_l:<{width}}    {head_r}")
        for i in range(max(len(left), len(right))):
            a = left[i] if i < len(left) else ""
            b = right[i] if i < len(right) else ""
            parts.append(f"{a:<{width}}    {b}".rstrip())
        parts.append("")
    parts += ["Findings of the paper, checked here:"]
    parts += [f"  {f.line()}" for f in report.findings]
    return "\n".join(parts)


def _plain(t: Table) -> list[str]:
    """A table as aligned plain-text lines."""
    cells = [[c for c in t.columns]] + [[_cell(r.get(c)) for c in t.columns] for r in t.rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(t.columns))]
    return ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip() for row in cells]


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if math.isinf(v):
            return "∞"
        return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"
    if isinstance(v, list):
        return " ".join(_cell(x) for x in v)
    return str(v)
