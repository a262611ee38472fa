"""Where things are: the repository root, and the real recordings of other labs beside it."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the checkout: tests/support/ is two levels below it

# shared/ lies beside the checkout (here and in CI's fresh clone).
REAL_DATA = ROOT.parent / "shared" / "data" / "real"
if not REAL_DATA.is_dir():
    REAL_DATA = Path("/work/shared/data/real")
