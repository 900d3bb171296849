"""Code version and environment, recorded in every result file, policy and dive log."""

from __future__ import annotations

import functools
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

from garbi_hil import __version__

_REPO = Path(__file__).resolve().parents[2]  # garbi_hil/io/provenance.py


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
    """Library versions, the platform and the CPU model. Training is the same bits on
    every x86-64 CPU (docs/reproducibility.md); speeds and the peers' torch results are
    not, so every result file says which CPU made it."""
    versions = {"python": sys.version.split()[0], "platform": platform.platform(),
                "cpu": cpu_model()}
    for dist in ("numpy", "scipy", "numba", "pymavlink", "eclipse-zenoh", "opencv-python-headless",
                 "mcap"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return versions


@functools.cache
def cpu_model() -> str:
    """The CPU's model name with its family and model numbers (/proc/cpuinfo; virtual
    machines often name only the brand), or what the platform says."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key in ("model name", "cpu family", "model") and key not in fields:
                fields[key] = value.strip()
            if not line.strip():  # the first processor is enough
                break
    except OSError:
        pass
    name = fields.get("model name") or platform.processor() or ""
    if "cpu family" in fields and "model" in fields:
        name += f" (family {fields['cpu family']}, model {fields['model']})"
    return name


def machine() -> dict[str, object]:
    """Which machine gave a figure, and how busy it was: speeds here differ by about 2.5x
    from one machine to the next, so a figure without its machine means little."""
    model = cpu_model()
    import os
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    return {"cpu": model, "cpus": os.cpu_count(), "load_average_1_5_15": load,
            "node": platform.node()}


def result_record(bench: str, argv: list[str], results: object,
                  figures: list[dict[str, object]],
                  module: str | None = None) -> dict[str, object]:
    """The JSON a benchmark writes with ``--json``: what ran, on which code and machine,
    the raw results, and the headline figures ``python -m bench.tables`` puts into the docs
    (each ``{"figure": ..., "value": ..., "target": ...}``). ``module`` is what ``python -m``
    ran (default ``bench.<bench>``; a study names its own, e.g. ``studies.adapt.run``)."""
    import time
    command = ["python", "-m", module or f"bench.{bench}", *argv]
    return {"bench": bench, "command": " ".join(command),
            "argv": list(argv), "code_version": code_version(), "environment": environment(),
            "machine": machine(),
            "measured_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "figures": figures, "results": results}


def write_result(path: str | Path, bench: str, argv: list[str], results: object,
                 figures: list[dict[str, object]], indent: int = 1,
                 module: str | None = None) -> dict[str, object]:
    """Write ``result_record(...)`` as JSON to ``path`` (folders made), atomically: a run
    that dies or fills the disk while writing leaves the old file, never half a new one.
    Returns the record."""
    import json

    from garbi_hil.io.atomic import atomic_save
    record = result_record(bench, argv, results, figures, module)
    with atomic_save(path, "w", durable=False, encoding="utf-8") as handle:
        handle.write(json.dumps(record, indent=indent) + "\n")
    return record
