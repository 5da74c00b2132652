"""Damaged tubs: bad JPEGs and escaping image names are refused with clear errors, corrupt frames never reach
cv2 raw, and `tub check` / `tub repair` report and salvage a damaged copy of the donkeycar fixture."""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivelab.core.recording import SessionMeta, SessionReader, SessionWriter
from tests.recording_helpers import append_frame
from tests.unit.trainer.trainer_synthetic import FIXTURE_TUB, jpeg_of_value
from trainer.cli import add_commands
from trainer.datasets import DatasetConfig, build_dataset, runs_of
from trainer.errors import DatasetError, TrainerError, TubError
from trainer.sources import open_session, open_tub
from trainer.tub import read_tub
from trainer.tub_session import import_tub

RECORDS, DELETED = 40, {5, 6, 30}  # the fixture: catalogs of 16, 16 and 8 records


def _copy(tmp_path: Path) -> Path:
    dst = tmp_path / "tub"
    shutil.copytree(FIXTURE_TUB, dst)
    for p in [dst, *dst.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    return dst


def _image(tub: Path, index: int) -> Path:
    return tub / "images" / f"{index}_cam_image_array_.jpg"


def _rewrite(tub: Path, index: int, **changes: Any) -> None:
    """Change fields of record `index` in its catalog line, keeping the catalog_manifest consistent."""
    cat = tub / f"catalog_{index // 16}.catalog"
    lines = cat.read_text().splitlines(keepends=True)
    rec = json.loads(lines[index % 16])
    rec.update(changes)
    lines[index % 16] = json.dumps(rec, sort_keys=True) + "\n"
    cat.write_text("".join(lines))
    cm = cat.with_suffix(".catalog_manifest")
    manifest = json.loads(cm.read_text())
    manifest["line_lengths"] = [len(ln) for ln in lines]
    cm.write_text(json.dumps(manifest) + "\n")


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers())
    args = parser.parse_args(list(argv))
    return int(args.func(args))


GARBAGE_JPEGS = {
    "empty": b"",
    "garbage": b"this is not a jpeg at all" * 20,
    "cut off": None,  # the first half of the real image (a partial write)
    "garbage after a JPEG header": b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4 + b"\xff\xd9",
}


@pytest.mark.parametrize("kind", list(GARBAGE_JPEGS))
def test_tub_import_refuses_a_bad_jpeg_naming_record_and_file(tmp_path: Path, kind: str) -> None:
    tub = _copy(tmp_path)
    image = _image(tub, 12)
    data = GARBAGE_JPEGS[kind]
    image.write_bytes(image.read_bytes()[: image.stat().st_size // 2] if data is None else data)
    with pytest.raises(TubError, match=r"record 12 \(.*12_cam_image_array_\.jpg\)") as err:
        import_tub(tub, tmp_path / "session")
    assert "tub repair" in str(err.value)
    assert not (tmp_path / "session").exists()


@pytest.mark.parametrize("name", ["../../x.jpg", "../manifest.json", "/etc/passwd", "sub/3.jpg", ".."])
def test_image_names_outside_the_images_folder_are_refused(tmp_path: Path, name: str) -> None:
    tub = _copy(tmp_path)
    (tmp_path / "x.jpg").write_bytes(_image(tub, 3).read_bytes())  # what ../../x.jpg would reach
    _rewrite(tub, 3, **{"cam/image_array": name})
    with pytest.raises(TubError, match=r"line 4: record 3: image .*not a"):
        read_tub(tub)
    with pytest.raises(TubError, match="record 3"):
        import_tub(tub, tmp_path / "session")
    assert not (tmp_path / "session").exists()
    from trainer.tub_repair import scan_tub

    scan = scan_tub(tub)  # the check lists it as a lost record, never reading the file
    assert [(p.index, p.lost) for p in scan.lost] == [(3, True)] and len(scan.records) == RECORDS - 1


def test_a_catalog_name_outside_the_tub_is_refused(tmp_path: Path) -> None:
    tub = _copy(tmp_path)
    (tmp_path / "outside.catalog").write_bytes((tub / "catalog_1.catalog").read_bytes())
    lines = (tub / "manifest.json").read_text().splitlines()
    meta = json.loads(lines[4])
    meta["paths"][1] = "../outside.catalog"
    (tub / "manifest.json").write_text("\n".join([*lines[:4], json.dumps(meta)]) + "\n")
    with pytest.raises(TubError, match=r"line 5: catalog '\.\./outside\.catalog' is not a plain file name"):
        read_tub(tub)


def test_an_image_symlinked_out_of_the_tub_is_refused(tmp_path: Path) -> None:
    tub = _copy(tmp_path)
    outside = tmp_path / "secret.jpg"
    outside.write_bytes(_image(tub, 7).read_bytes())
    _image(tub, 7).unlink()
    _image(tub, 7).symlink_to(outside)
    with pytest.raises(TubError, match=r"record 7 refused: .*resolves outside"):
        read_tub(tub)


def test_training_on_a_tub_with_a_0_byte_jpeg_fails_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tub = _copy(tmp_path)
    _image(tub, 12).write_bytes(b"")
    with pytest.raises(DatasetError, match=r"tub:tub .* record 12: its JPEG cannot be decoded: empty"):
        build_dataset([open_tub(tub)], DatasetConfig())
    assert _cli("train", str(tub), "--epochs", "1", "--no-progress", "--out", str(tmp_path / "runs")) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "record 12" in err and "cv2" not in err


@pytest.mark.parametrize("jpeg", [b"", b"\xff\xd8\xff\xe0 not really", b"\x00" * 100])
def test_a_corrupt_jpeg_in_a_recorded_session_is_a_dataset_error(tmp_path: Path, jpeg: bytes) -> None:
    path = tmp_path / "session"
    meta = SessionMeta(session_id="s", car_id="c", created_at=time.time(), source="sim", mode="user")
    with SessionWriter.create(path, meta) as writer:
        for i in range(6):
            append_frame(
                writer,
                segment="b",
                seq=i,
                capture_time=i * 0.05,
                wall_time=meta.created_at + i,
                steering=0.0,
                throttle=0.3,
                mode="user",
                jpeg=jpeg if i == 4 else jpeg_of_value(i),
            )
    with open_session(path) as rs, pytest.raises(DatasetError, match=r"session:s .* record 4: its JPEG"):
        build_dataset([rs], DatasetConfig())


def test_check_says_an_intact_tub_is_intact(capsys: pytest.CaptureFixture[str]) -> None:
    assert _cli("tub", "check", str(FIXTURE_TUB), "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["intact"] and report["salvageable_records"] == RECORDS and report["problems"] == []


def _cut_last_line(tub: Path) -> None:  # a partial write: the last record of the last catalog loses its end
    cat = tub / "catalog_2.catalog"
    cat.write_bytes(cat.read_bytes()[:-40])


def _cut_middle_line(tub: Path) -> None:  # record 3's line loses its second half (newline kept)
    cat = tub / "catalog_0.catalog"
    lines = cat.read_bytes().split(b"\n")
    lines[3] = lines[3][: len(lines[3]) // 2]
    cat.write_bytes(b"\n".join(lines))


def _torn_write(tub: Path) -> None:  # record 3 cut mid-line and record 4 written straight after it
    cat = tub / "catalog_0.catalog"
    lines = cat.read_bytes().split(b"\n")
    lines[3:5] = [lines[3][:50] + lines[4]]
    cat.write_bytes(b"\n".join(lines))


def _zero_byte_image(tub: Path) -> None:
    _image(tub, 3).write_bytes(b"")


def _deleted_record_lost(tub: Path) -> None:  # a deleted record's image is garbage: the record is lost
    _image(tub, 30).write_bytes(b"junk")


@pytest.mark.parametrize(
    ("damage", "lost", "message"),
    [
        (_cut_last_line, 39, "last line cut off"),
        (_cut_middle_line, 3, "not a JSON record"),
        (_torn_write, 3, "merged"),
        (_zero_byte_image, 3, "empty (0 bytes)"),
        (_deleted_record_lost, 30, "not a JPEG"),
    ],
)
def test_check_reports_and_repair_salvages_every_other_record(  # type: ignore[no-untyped-def]
    tmp_path: Path, capsys: pytest.CaptureFixture[str], damage, lost: int, message: str
) -> None:
    tub = _copy(tmp_path)
    damage(tub)
    before = {p: p.read_bytes() for p in tub.rglob("*") if p.is_file()}
    with pytest.raises(TubError):
        import_tub(tub, tmp_path / "refused")
    assert _cli("tub", "check", str(tub)) == 1
    out = capsys.readouterr().out
    assert message in out and "[lost]" in out and "tub repair" in out

    assert _cli("tub", "repair", str(tub), "--out", str(tmp_path / "fixed"), "--json") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["records_salvaged"] == RECORDS - 1 and report["records_lost"] == 1
    assert {p.read_bytes() for p in tub.rglob("*") if p.is_file()} == set(before.values())  # untouched
    fixed = read_tub(tmp_path / "fixed")  # a valid tub again: the strict reader takes it
    original = read_tub(FIXTURE_TUB)
    kept = [r for r in original.records if r.index != lost]
    seqs = [r.values.get("drivelab/seq", r.index) for r in fixed.records]
    assert seqs == [r.index for r in kept]  # the original index survives renumbering
    assert [r.values["user/angle"] for r in fixed.records] == [r.values["user/angle"] for r in kept]
    assert [fixed.jpeg(r) for r in fixed.records] == [original.jpeg(r) for r in kept]
    assert {seqs[i] for i in fixed.deleted} == DELETED - {lost}  # deletion marks follow their records
    report_lost = report["lost"]
    assert len(report_lost) == 1 and message in report_lost[0]["message"]

    # imported, the lost frame is a seq gap: no training window spans it
    import_tub(tmp_path / "fixed", tmp_path / "session")
    with SessionReader(tmp_path / "session") as reader:
        assert [f.seq for f in reader] == [r.index for r in kept]
    with open_session(tmp_path / "session") as rs:
        ends = {int(rs.seq[r[-1]]) for r in runs_of(rs)}
        assert lost == 39 or lost - 1 in ends or lost - 1 in DELETED


def test_a_cut_manifest_line_loses_only_the_deletion_marks(tmp_path: Path) -> None:
    tub = _copy(tmp_path)
    manifest = tub / "manifest.json"
    manifest.write_bytes(manifest.read_bytes()[:-30])  # donkeycar rewrites line 5 after every record
    from trainer.tub_repair import repair_tub, scan_tub

    with pytest.raises(TubError):
        read_tub(tub)
    scan = scan_tub(tub)
    assert len(scan.records) == RECORDS and not scan.deleted
    assert [p.message for p in scan.lost] == [
        p.message for p in scan.lost if "deletion marks lost" in p.message
    ]
    report = repair_tub(tub, tmp_path / "fixed")
    assert not report.renumbered and len(read_tub(tmp_path / "fixed").records) == RECORDS


def test_nothing_salvageable_is_a_clear_error(tmp_path: Path) -> None:
    tub = _copy(tmp_path)
    from trainer.tub_repair import scan_tub

    (tub / "manifest.json").write_text("garbage\n")
    with pytest.raises(TrainerError, match="inputs and types"):
        scan_tub(tub)
    assert _cli("tub", "repair", str(tub), "--out", str(tmp_path / "fixed")) == 1
    assert not np.any([p.exists() for p in [tmp_path / "fixed"]])
