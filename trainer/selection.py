"""Which recordings a run trains on, chosen by their metadata (session.json), and the run's speed label.

`select_data` takes the paths given to `drivelab train`: a session folder (session.json) or a Donkey tub
(manifest.json) is itself; any other folder stands for the sessions directly inside it (a server's
`<data dir>/sessions`, say), in the order they were recorded. With tags or a speed label to match, the
sessions found in folders are kept when they match (all the tags, and the label), and a session named on
its own must match, or the selection is refused: it was asked for by name. A tub has no metadata to match.

`run_speed` is the speed label the run's card gets: the one its sessions agree on. When they disagree, or
some have a label and some none, it does not guess: it refuses and names each session's label.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from drivelab.core import recording as rec
from trainer.errors import SelectionError

TUB_MANIFEST = "manifest.json"


@dataclass(frozen=True)
class Selected:
    """One recording chosen for a run: its folder and, for a session, its metadata."""

    path: Path
    meta: rec.SessionMeta | None  # None: a Donkey tub (no session.json)


def _read(path: Path) -> rec.SessionMeta:
    try:
        return rec.read_meta(path)
    except rec.RecordingError as exc:
        raise SelectionError(f"{path}: {exc}") from exc


def _matches(meta: rec.SessionMeta, tags: Sequence[str], speed_label: str | None) -> bool:
    return set(tags) <= set(meta.tags) and (speed_label is None or meta.speed_label == speed_label)


def _wanted(tags: Sequence[str], speed_label: str | None) -> str:
    parts = [f"tag {t!r}" for t in tags] + ([f"speed label {speed_label!r}"] if speed_label else [])
    return " and ".join(parts)


def select_data(
    paths: Iterable[str | Path], *, tags: Sequence[str] = (), speed_label: str | None = None
) -> list[Selected]:
    """The recordings to train on, in the order given (a folder's sessions by their start); see the module."""
    try:
        tags = rec.check_tags(tags)
        if speed_label is not None:
            rec.check_tag(speed_label, "speed label")
    except ValueError as exc:
        raise SelectionError(str(exc)) from None
    filtering = bool(tags) or speed_label is not None
    out: list[Selected] = []
    for raw in paths:
        p = Path(raw)
        if (p / rec.META_FILE).is_file():
            meta = _read(p)
            if filtering and not _matches(meta, tags, speed_label):
                raise SelectionError(
                    f"{p}: named on its own but does not carry {_wanted(tags, speed_label)} "
                    f"(its tags: {list(meta.tags)}, speed label: {meta.speed_label!r})"
                )
            out.append(Selected(p, meta))
        elif (p / TUB_MANIFEST).is_file():
            if filtering:
                raise SelectionError(f"{p}: a Donkey tub has no tags or speed label to select it by")
            out.append(Selected(p, None))
        elif p.is_dir():
            found = [(c, _read(c)) for c in sorted(p.iterdir()) if (c / rec.META_FILE).is_file()]
            if not found:
                raise SelectionError(f"{p}: neither a session, a tub, nor a folder of sessions")
            kept = [Selected(c, m) for c, m in found if _matches(m, tags, speed_label)]
            if not kept:
                raise SelectionError(
                    f"{p}: none of its {len(found)} sessions carries {_wanted(tags, speed_label)}"
                )
            out.extend(sorted(kept, key=lambda s: (s.meta.created_at if s.meta else 0.0, s.path.name)))
        else:
            raise SelectionError(f"{p}: no such folder")
    resolved = [s.path.resolve() for s in out]
    if len(set(resolved)) != len(resolved):
        raise SelectionError("a recording is selected twice (named and inside a folder given?)")
    return out


def run_speed(selected: Sequence[Selected], given: str | None = None) -> str | None:
    """The run's speed label: `given` (checked against the sessions' own), else the one the sessions agree
    on (None when none has one). Raises SelectionError rather than guess (see the module)."""
    labels = {str(s.path): (s.meta.speed_label if s.meta else None) for s in selected}
    if given is not None:
        try:
            rec.check_tag(given, "speed label")
        except ValueError as exc:
            raise SelectionError(str(exc)) from None
        other = {p: lab for p, lab in labels.items() if lab is not None and lab != given}
        if other:
            listed = ", ".join(f"{p}: {lab!r}" for p, lab in other.items())
            raise SelectionError(
                f"--speed {given!r}, but the sessions say otherwise ({listed}): fix their speed_label "
                "(PATCH /api/sessions/{id}) or train them apart"
            )
        return given
    distinct = set(labels.values())
    if len(distinct) > 1:
        listed = ", ".join(
            f"{Path(p).name}: {'none' if lab is None else repr(lab)}" for p, lab in labels.items()
        )
        raise SelectionError(
            f"the sessions disagree on their speed label ({listed}); the run's card needs one: train "
            "sessions of one speed together (--speed-label selects them), or give --speed to say it"
        )
    return distinct.pop() if distinct else None
