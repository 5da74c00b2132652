"""Step functions for the study runner's own tests: each writes a number, adds its dependencies' numbers,
and appends its key to a ledger file, so a test can count what really ran."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

STEP_VERSION = "1"


def number(params: dict[str, Any], deps: dict[str, Any], out: Path) -> dict[str, Any]:
    with open(params["ledger"], "a", encoding="utf-8") as f:
        f.write(params["name"] + "\n")
    time.sleep(float(params.get("sleep", 0.0)))
    if params.get("fail"):
        raise ValueError(f"{params['name']} was asked to fail")
    total = int(params["value"]) + sum(int((d.path / "value.txt").read_text()) for d in deps.values())
    (out / "value.txt").write_text(str(total))
    print(f"{params['name']} = {total}")
    return {"value": total}
