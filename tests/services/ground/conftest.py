"""Fixtures of the ground-station tests; the fake vehicle lives in ground_fake.py (put on sys.path here)."""

from __future__ import annotations

import sys
from pathlib import Path

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:
    sys.path.insert(0, HERE)

from ground_fake import ground, vehicle  # noqa: E402,F401  (fixtures)
