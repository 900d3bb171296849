"""Code version and environment, recorded in every result file, policy and dive log."""

from __future__ import annotations

import functools
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from garbi_hil import __version__

_REPO = Path(__file__).resolve().parent.parent


@functools.cache
def code_version() -> str:
    """Package version plus the git commit (and '-dirty') when run from a checkout."""
    try:
        out = subprocess.run(["git", "-C", str(_REPO), "describe", "--always", "--dirty",
                              "--abbrev=12"], capture_output=True, text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            return f"{__version__}+g{out.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    return __version__


def environment() -> dict[str, str]:
    versions = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in ("numpy", "scipy", "numba", "pymavlink", "eclipse-zenoh", "opencv-python-headless",
                 "mcap"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return versions
