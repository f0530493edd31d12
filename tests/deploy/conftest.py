"""Fixtures of the deploy tests: systemd-analyze on unit files; helpers next to the tests importable."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

# helper modules (secure_bus.py) live next to the tests
sys.path.append(str(Path(__file__).resolve().parent))


@pytest.fixture
def systemd_verify():
    """verify(unit_files, tmp_dir, prefix="/opt/lars") -> CompletedProcess; skips without systemd-analyze."""
    return _systemd_verify


def _systemd_verify(unit_files: list[Path], tmp: Path, prefix: str = "/opt/lars") -> subprocess.CompletedProcess:
    """`systemd-analyze verify` on copies whose ExecStart points at a stub `lars` (verify insists
    that the binary exists). Returns the completed process; skips where systemd-analyze is missing."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    stub = tmp / "stub" / "venv" / "bin" / "lars"
    stub.parent.mkdir(parents=True, exist_ok=True)
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    d = tmp / "units"
    d.mkdir(exist_ok=True)
    copies = []
    for f in unit_files:
        c = d / f.name
        c.write_text(f.read_text().replace(f"{prefix}/venv/bin/lars", str(stub)))
        copies.append(c)
    return subprocess.run([tool, "verify", *map(str, copies)], capture_output=True, text=True, timeout=60)
