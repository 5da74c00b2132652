"""Where the data fixtures written by other tools lie (tests/fixtures/README.md): inside the repository."""

from pathlib import Path

FIXTURES = Path(__file__).resolve().parent / "fixtures"
DONKEY_TUB_V2 = FIXTURES / "donkey-tub-v2"  # written by donkeycar 5.3
RECORDING_V1 = FIXTURES / "recording-v1"  # written by drivelab's first landing (recording format 1)
RECORDING_V2 = FIXTURES / "recording-v2"  # written by drivelab at commit 11a24b4 (recording format 2)
