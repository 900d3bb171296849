"""What `pip install .` puts into site-packages: our packages and the shipped policy, and
nothing under a generic top-level name such as `tools`."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(180)
def test_wheel_contents(tmp_path):
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-w",
                            str(tmp_path), str(ROOT)], capture_output=True, text=True,
                           timeout=170)
    assert built.returncode == 0, built.stderr[-2000:]
    wheel = next(tmp_path.glob("garbi_hil-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    top_level = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top_level == {"garbi_hil", "firmware_emulator"}, top_level
    assert "garbi_hil/_shipped_policies/garbi_target_reaching.npz" in names
    assert "garbi_hil/_shipped_policies/README.md" in names
    entry_points = zipfile.ZipFile(wheel).read(
        next(n for n in names if n.endswith("entry_points.txt"))).decode()
    for command in ("garbi-train", "garbi-eval", "garbi-emulator", "garbi-agent", "garbi-log",
                    "garbi-transfer"):
        assert command in entry_points
