"""donkeycar 5.3's own tub reader (from its PyPI wheel) reads a tub that `drivelab tub export` wrote."""

from __future__ import annotations

import importlib.util
import sys
import types
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from drivelab.core.recording import SessionReader
from tests.unit.trainer.trainer_synthetic import FIXTURE_TUB
from trainer.tub_session import export_session, import_tub

# `make test` downloads the wheel (no dependencies: donkeycar pins numpy<2) into the venv.
WHEEL = Path(sys.prefix) / "peers" / "donkeycar-5.3.0-py3-none-any.whl"


@pytest.fixture
def donkey_tub_class(tmp_path: Path) -> Iterator[type]:
    """donkeycar.parts.tub_v2.Tub, loaded from the wheel without donkeycar's heavy package __init__."""
    if not WHEEL.is_file():
        pytest.fail(f"{WHEEL} is missing: `make test` downloads it (pip download --no-deps donkeycar==5.3.0)")
    src = tmp_path / "donkeycar-src"
    with zipfile.ZipFile(WHEEL) as wheel:
        for name in ("donkeycar/parts/datastore_v2.py", "donkeycar/parts/tub_v2.py"):
            wheel.extract(name, src)
    saved = {k: v for k, v in sys.modules.items() if k == "donkeycar" or k.startswith("donkeycar.")}
    for pkg, path in (("donkeycar", src / "donkeycar"), ("donkeycar.parts", src / "donkeycar" / "parts")):
        module = types.ModuleType(pkg)
        module.__path__ = [str(path)]
        sys.modules[pkg] = module
    try:
        for name in ("donkeycar.parts.datastore_v2", "donkeycar.parts.tub_v2"):
            file = src / (name.replace(".", "/") + ".py")
            spec = importlib.util.spec_from_file_location(name, file)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            spec.loader.exec_module(module)
        yield sys.modules["donkeycar.parts.tub_v2"].Tub
    finally:
        for k in [k for k in sys.modules if k == "donkeycar" or k.startswith("donkeycar.")]:
            del sys.modules[k]
        sys.modules.update(saved)


def test_donkeycar_reads_an_exported_tub(tmp_path: Path, donkey_tub_class: type) -> None:
    import_tub(FIXTURE_TUB, tmp_path / "session")
    export_session(tmp_path / "session", tmp_path / "tub", max_len=7)  # several catalogs, as donkeycar writes

    tub = donkey_tub_class(str(tmp_path / "tub"), read_only=True)
    try:
        records = list(tub)
        deleted = set(tub.manifest.deleted_indexes)
        sessions = tub.manifest.manifest_metadata["sessions"]["all_full_ids"]
    finally:
        tub.close()

    with SessionReader(tmp_path / "session") as session:
        kept = [f for f in session if f.index not in session.deleted]
        assert deleted == set(session.deleted) == {5, 6, 30}
        assert sorted(sessions) == sorted({f.segment for f in session})
        assert [r["_index"] for r in records] == [f.index for f in kept]
        assert [r["user/angle"] for r in records] == pytest.approx([f.steering for f in kept])
        assert [r["user/throttle"] for r in records] == pytest.approx([f.throttle for f in kept])
        assert [r["_session_id"] for r in records] == [f.segment for f in kept]
        for record, frame in zip(records, kept, strict=True):
            image_path = tmp_path / "tub" / "images" / record["cam/image_array"]
            assert image_path.read_bytes() == frame.jpeg  # exported as received, no re-encoding
            assert np.asarray(Image.open(image_path)).shape == (120, 160, 3)
