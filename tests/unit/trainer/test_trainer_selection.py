"""Choosing training data by session metadata, and the run's speed label (trainer/selection.py)."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivelab.core import recording as rec
from trainer.errors import SelectionError
from trainer.selection import run_speed, select_data


def _session(
    root: Path, name: str, created: float, *, tags: tuple[str, ...] = (), speed: str | None = None
) -> Path:
    meta = rec.SessionMeta(
        session_id=name, car_id="sim-1", created_at=created, source="live", tags=tags, speed_label=speed
    )
    rec.SessionWriter.create(root / name, meta).close()
    return root / name


def _tub(root: Path) -> Path:
    (root / "tub").mkdir()
    (root / "tub" / "manifest.json").write_text("{}")
    return root / "tub"


def test_a_folder_of_sessions_is_filtered_by_tags_and_label_in_recording_order(tmp_path: Path) -> None:
    data = tmp_path / "sessions"
    late = _session(data, "a-late", 30.0, tags=("slow", "lamp"), speed="slow")
    early = _session(data, "b-early", 10.0, tags=("slow",), speed="slow")
    _session(data, "c-fast", 20.0, tags=("fast",), speed="fast")
    (data / "not-a-session").mkdir()
    assert [s.path for s in select_data([data], tags=["slow"])] == [early, late]
    assert [s.path for s in select_data([data], tags=["slow", "lamp"])] == [late]
    assert [s.path.name for s in select_data([data], speed_label="fast")] == ["c-fast"]
    assert [s.path.name for s in select_data([data])] == ["b-early", "c-fast", "a-late"]
    with pytest.raises(SelectionError, match="none of its 3 sessions carries tag 'wet'"):
        select_data([data], tags=["wet"])


def test_a_session_named_on_its_own_must_match_and_a_tub_cannot(tmp_path: Path) -> None:
    s = _session(tmp_path, "s", 1.0, tags=("fast",))
    assert [x.path for x in select_data([s])] == [s]
    with pytest.raises(SelectionError, match="named on its own but does not carry tag 'slow'"):
        select_data([s], tags=["slow"])
    tub = _tub(tmp_path)
    assert select_data([tub])[0].meta is None
    with pytest.raises(SelectionError, match="tub has no tags"):
        select_data([tub], tags=["slow"])
    with pytest.raises(SelectionError, match="selected twice"):
        select_data([s, tmp_path])
    with pytest.raises(SelectionError, match="no such folder"):
        select_data([tmp_path / "gone"])
    with pytest.raises(SelectionError, match="lowercase"):
        select_data([s], tags=["Slow"])


def test_the_run_speed_is_the_one_the_sessions_agree_on_and_never_a_guess(tmp_path: Path) -> None:
    a = _session(tmp_path, "a", 1.0, speed="slow")
    b = _session(tmp_path, "b", 2.0, speed="slow")
    fast = _session(tmp_path, "f", 3.0, speed="fast")
    bare = _session(tmp_path, "n", 4.0)
    assert run_speed(select_data([a, b])) == "slow"
    assert run_speed(select_data([bare])) is None
    with pytest.raises(SelectionError, match=r"disagree on their speed label \(a: 'slow', f: 'fast'\)"):
        run_speed(select_data([a, fast]))
    with pytest.raises(SelectionError, match="n: none"):
        run_speed(select_data([a, bare]))
    assert run_speed(select_data([a, bare]), "slow") == "slow"  # said by the operator, for the unlabelled
    with pytest.raises(SelectionError, match="--speed 'slow', but the sessions say otherwise"):
        run_speed(select_data([a, fast]), "slow")
    assert run_speed(select_data([_tub(tmp_path)]), "fast") == "fast"
