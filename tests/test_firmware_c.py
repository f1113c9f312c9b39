"""The C unit tests of the firmware core (make -C firmware test), run from pytest."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

FIRMWARE = Path(__file__).resolve().parent.parent / "firmware"


@pytest.mark.timeout(120)
def test_firmware_c_unit_tests_pass():
    if shutil.which("gcc") is None or shutil.which("make") is None:
        pytest.skip("gcc/make not installed: the C core cannot be built here (apt-get install gcc make)")
    r = subprocess.run(["make", "-C", str(FIRMWARE), "test"], capture_output=True, text=True, timeout=110)
    assert r.returncode == 0, r.stdout + r.stderr
    assert " 0 failures" in r.stdout
    assert "test_vectors                             ok" in r.stdout
