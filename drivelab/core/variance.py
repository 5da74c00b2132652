"""The names of a real lab's variance sources and their text form ('all', 'none', 'compute,pace').

What each source does lives in the simulator (`drivelab.sim.variance`); this module is only the vocabulary,
so a run spec (`drivelab.core.runs.RunSpec.variance`) can be validated without importing the simulator.
"""

from __future__ import annotations

from collections.abc import Iterable

VARIANCE_SOURCES: tuple[str, ...] = (
    "compute",
    "lighting",
    "start_pose",
    "friction",
    "servo",
    "battery",
    "pace",
)


def variance_sources(text: str) -> tuple[str, ...]:
    """'all' | 'none' | a comma-separated list of sources -> the sources on, in `VARIANCE_SOURCES` order.

    Raises ValueError naming the sources known when the text is empty or names an unknown one."""
    if not isinstance(text, str):
        raise ValueError(f"variance must be a string (all, none or a list of sources), got {text!r}")
    words = text.strip().lower()
    if words == "all":
        return VARIANCE_SOURCES
    if words == "none":
        return ()
    names = [part.strip() for part in words.split(",") if part.strip()]
    unknown = [n for n in names if n not in VARIANCE_SOURCES]
    if not names or unknown:
        raise ValueError(
            f"variance must be all, none or a comma-separated list of {', '.join(VARIANCE_SOURCES)}; "
            f"got {text!r}"
        )
    return tuple(n for n in VARIANCE_SOURCES if n in names)


def variance_text(on: Iterable[str]) -> str:
    """The canonical text of a set of sources: 'all', 'none' or the sources in `VARIANCE_SOURCES` order."""
    chosen = set(on)
    unknown = chosen - set(VARIANCE_SOURCES)
    if unknown:
        raise ValueError(f"unknown variance sources {sorted(unknown)}: known {', '.join(VARIANCE_SOURCES)}")
    if len(chosen) == len(VARIANCE_SOURCES):
        return "all"
    return ",".join(n for n in VARIANCE_SOURCES if n in chosen) or "none"
