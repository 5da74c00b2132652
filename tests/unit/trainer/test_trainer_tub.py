"""Donkey tub v2: the donkeycar fixture reads right, written tubs match its layout, bad tubs fail clearly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from drivelab.core.recording import SessionReader
from tests.unit.trainer.trainer_synthetic import FIXTURE_TUB
from trainer.cli import add_commands
from trainer.errors import TubError
from trainer.tub import TubLayout, TubRow, image_name, read_tub, write_tub
from trainer.tub_session import export_session, import_tub


def test_fixture_reads_with_records_deletions_and_sessions() -> None:
    tub = read_tub(FIXTURE_TUB)
    assert len(tub.records) == 40 and tub.max_len == 16
    assert tub.deleted == {5, 6, 30}
    assert tub.sessions == ["26-12-14_0", "26-12-14_1"]
    assert [r.session_id for r in tub.records].count("26-12-14_0") == 24
    assert tub.records[39].values["user/angle"] == pytest.approx(0.08755335997527802)
    assert tub.jpeg(tub.records[0])[:2] == b"\xff\xd8"
    assert image_name(7) == "7_cam_image_array_.jpg"


def test_written_catalogs_are_byte_identical_to_donkeycars(tmp_path: Path) -> None:
    tub = read_tub(FIXTURE_TUB)
    rows = [TubRow(r.session_id, r.timestamp_ms, r.values, tub.jpeg(r)) for r in tub.records]
    layout = TubLayout(tub.inputs, tub.types, tub.metadata, max_len=16, created_at=1.0)
    out = write_tub(tmp_path / "tub", rows, layout, sorted(tub.deleted))
    for n in range(3):
        name = f"catalog_{n}.catalog"
        assert (out / name).read_bytes() == (FIXTURE_TUB / name).read_bytes()
        mine = json.loads((out / f"{name}_manifest").read_text())
        theirs = json.loads((FIXTURE_TUB / f"{name}_manifest").read_text())
        assert list(mine) == list(theirs) and mine["line_lengths"] == theirs["line_lengths"]
        assert mine["path"] == theirs["path"] and mine["start_index"] == theirs["start_index"]
    lines = (out / "manifest.json").read_text().splitlines()
    fixture_lines = (FIXTURE_TUB / "manifest.json").read_text().splitlines()
    assert len(lines) == 5 and lines[:3] == fixture_lines[:3] and lines[4] == fixture_lines[4]
    assert json.loads(lines[3])["sessions"] == json.loads(fixture_lines[3])["sessions"]
    assert sorted(p.name for p in (out / "images").iterdir()) == sorted(
        p.name for p in (FIXTURE_TUB / "images").iterdir()
    )


def _copy(tmp_path: Path) -> Path:
    dst = tmp_path / "tub"
    shutil.copytree(FIXTURE_TUB, dst)
    for p in [dst, *dst.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dst


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda t: (t / "manifest.json").unlink(), "no manifest.json"),
        (lambda t: (t / "manifest.json").write_text('["cam/image_array"]\n'), "expected 5 JSON lines"),
        (
            lambda t: (t / "catalog_2.catalog").write_bytes((t / "catalog_2.catalog").read_bytes()[:-40]),
            "cut off",
        ),
        (lambda t: (t / "catalog_1.catalog_manifest").unlink(), "missing"),
        (lambda t: (t / "images" / "12_cam_image_array_.jpg").unlink(), "image of record 12 is missing"),
        (lambda t: (t / "catalog_0.catalog").write_text("{}\n" * 16), "characters"),
    ],
)
def test_corrupt_or_partial_tubs_raise_clear_errors(tmp_path: Path, damage, message: str) -> None:  # type: ignore[no-untyped-def]
    tub = _copy(tmp_path)
    damage(tub)
    with pytest.raises(TubError, match=message):
        read_tub(tub)


def test_fixture_imports_as_a_session(tmp_path: Path) -> None:
    report = import_tub(FIXTURE_TUB, tmp_path / "s")
    assert (
        report.records == 40
        and report.deleted == [5, 6, 30]
        and report.sessions == ["26-12-14_0", "26-12-14_1"]
    )
    tub = read_tub(FIXTURE_TUB)
    with SessionReader(tmp_path / "s") as reader:
        assert len(reader) == 40 and reader.deleted == {5, 6, 30}
        assert reader.meta.source == "tub-import"
        assert reader.meta.provenance["tub"]["metadata"]["track"] == "tartu17"
        records = list(reader)
    assert [r.segment for r in records] == [r.session_id for r in tub.records]
    assert [r.steering for r in records] == [r.values["user/angle"] for r in tub.records]
    assert [r.throttle for r in records] == [r.values["user/throttle"] for r in tub.records]
    assert [r.jpeg for r in records] == [tub.jpeg(r) for r in tub.records]
    assert [r.seq for r in records] == list(range(40))


def test_exported_tub_reimports_identically(tmp_path: Path) -> None:
    import_tub(FIXTURE_TUB, tmp_path / "a")
    export_session(tmp_path / "a", tmp_path / "tub", max_len=7)
    exported = read_tub(tmp_path / "tub")
    assert len(exported.records) == 40 and exported.deleted == {5, 6, 30} and len(exported.sessions) == 2
    import_tub(tmp_path / "tub", tmp_path / "b")
    with SessionReader(tmp_path / "a") as a, SessionReader(tmp_path / "b") as b:
        assert list(a) == list(b) and a.deleted == b.deleted


def test_tub_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers())
    args = parser.parse_args(["tub", "import", str(FIXTURE_TUB), str(tmp_path / "s"), "--json"])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["deleted"] == [5, 6, 30]
    args = parser.parse_args(["tub", "export", str(tmp_path / "s"), str(tmp_path / "t"), "--json"])
    assert args.func(args) == 0
    assert read_tub(json.loads(capsys.readouterr().out)["tub_path"]).deleted == {5, 6, 30}
    args = parser.parse_args(["tub", "import", str(tmp_path / "nothing"), str(tmp_path / "s2")])
    assert args.func(args) == 1
    assert "not a folder" in capsys.readouterr().err


def test_a_tub_with_records_out_of_order_is_refused_and_leaves_nothing(tmp_path: Path) -> None:
    tub = read_tub(FIXTURE_TUB)
    rows = [TubRow(r.session_id, r.timestamp_ms, r.values, tub.jpeg(r)) for r in tub.records]
    for k, seq in ((3, 7), (4, 6)):  # the car's seq going backwards within one session
        rows[k] = TubRow(
            rows[k].session_id, rows[k].timestamp_ms, {**rows[k].values, "drivelab/seq": seq}, rows[k].jpeg
        )
    layout = TubLayout(
        [*tub.inputs, "drivelab/seq"], [*tub.types, "int"], tub.metadata, max_len=16, created_at=1.0
    )
    shuffled = write_tub(tmp_path / "tub", rows, layout, [])
    with pytest.raises(TubError, match="not after"):
        import_tub(shuffled, tmp_path / "session")
    assert not (tmp_path / "session").exists()


def test_every_frame_field_and_the_events_survive_export_and_import(tmp_path: Path) -> None:
    """The tub mapping is derived from the frame schema: pose, speed, latency, battery_v ... and the
    session's laps and commands come back; only deletion marks travel as Donkey's deleted_indexes."""
    from drivelab.core.events import Event, EventKind, EventSource
    from drivelab.core.recording import SessionMeta, SessionWriter, mark_deleted
    from drivelab.core.wire import FrameHeader

    src = tmp_path / "src"
    meta = SessionMeta(session_id="src", car_id="sim-1", created_at=1.7e9, source="live")
    jpeg = FIXTURE_TUB.joinpath("images", "0_cam_image_array_.jpg").read_bytes()
    with SessionWriter.create(src, meta) as w:
        for i in range(6):
            h = FrameHeader(
                seq=i + 1, capture_time=5.0 + 0.05 * i, steering=0.1 * i, throttle=0.3, mode="pilot_steering",
                pilot_steering=0.1 * i, label=0.2, compute_ms=24.0, latency_ms=26.0, speed=1.2,
                pose=(1.0, 2.0, 0.5 * i), battery_v=7.9 - 0.01 * i,
            )  # fmt: skip
            w.append(h, jpeg, segment="boot-1", wall_time=1.7e9 + 0.05 * i)
        lap = Event(kind=EventKind.LAP, source=EventSource.SIM, eseq=1, lap=1, lap_time_s=14.2, seq=4)
        w.append_event(lap, wall_time=1.7e9 + 0.2, segment="boot-1")
        w.append_event(
            Event(kind=EventKind.THROTTLE, source=EventSource.OPERATOR, data={"throttle": 0.3}),
            wall_time=1.7e9,
        )
    mark_deleted(src, [2])
    export_session(src, tmp_path / "tub")
    import_tub(tmp_path / "tub", tmp_path / "back")
    with SessionReader(src) as a, SessionReader(tmp_path / "back") as b:
        assert [r.model_dump(exclude={"index"}) for r in a] == [r.model_dump(exclude={"index"}) for r in b]
        assert b.deleted == {2}
        kept = [e for e in a.events() if e.kind != "delete"]
        assert [e.model_dump() for e in b.events() if e.kind != "delete"] == [e.model_dump() for e in kept]
