"""Training, the agent's learning and the camera model give the same bits on every x86-64
CPU (issue 16): the digests of ``tests/cpu_dispatch_probe.py`` under every CPU-dispatch
setting this machine can vary, against each other and against golden values.

What each setting changes when code depends on it:

- ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA``: glibc's libm takes its SSE2 variants of
  exp, log, sin, atan2, ... instead of the FMA ones, whose last bits differ (the kernel
  and the core called them before portable_math);
- ``NUMBA_CPU_NAME=generic``: numba compiles for a baseline x86-64 (no AVX, no FMA), so
  any contraction or CPU-specific instruction selection would show;
- ``NPY_DISABLE_CPU_FEATURES`` and ``OPENBLAS_CORETYPE``: NumPy's SIMD transcendentals and
  OpenBLAS's matrix kernels for older CPUs (the policy's matmuls, tanh, exp and log, and the
  Savitzky-Golay pseudo-inverse went through them).

Two settings change what numba compiles (the default, and ``NUMBA_CPU_NAME=generic``). The
default uses the numba cache the rest of the suite uses (``train/numba_cache.py``), so the
kernel is compiled once per suite, by whichever test needs it first; the generic one
compiles afresh in a cache of its own, in parallel with the default. The others change only
what runs (glibc's variant is picked when the process loads libm, NumPy's and OpenBLAS's
at import), so they load the default setting's compiled code from its cache and run after
it, again in parallel.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

PROBE = Path(__file__).resolve().parents[1] / "cpu_dispatch_probe.py"
EPISODES = "30"
SETTINGS = {
    "default": {},
    "glibc libm without AVX2 and FMA": {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"},
    "numba for a generic x86-64": {"NUMBA_CPU_NAME": "generic"},
    "NumPy without AVX2/AVX-512, OpenBLAS for an old core": {
        "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4", "OPENBLAS_CORETYPE": "Prescott"},
}
COMPILES = ("default", "numba for a generic x86-64")
"""The settings that change numba's machine code, each with its own cache; the others
reuse the default's."""
GOLDEN = {
    # tests/cpu_dispatch_probe.py 30 on an AMD EPYC (Zen 3); being the same under every
    # setting above, they are the same on every x86-64 CPU. With the code before issue 16
    # the glibc setting changed the four kernel and core digests, and the NumPy/OpenBLAS
    # setting the agent's learning and the core's training.
    "agent/learning": "d5b4513266f04c861415a5e3990374ef0010ed0b41ecb0eea78bf4d4132c7bb1",
    "core/camera": "9af3a5bf1c99abe5a259b2d6939e430b850ecb9f7da8043d19f389d245558f93",
    "core/training": "79e381f43169a473494926d83e42fb3c86c6462adf908f22234ebafb29d9a0fe",
    "kernel/entropy": "0a77cfee3d53aacf341e8f88bfcee17238bd831d6bb87739b49b812c999e11ad",
    "kernel/faithful": "a4f5abb55fb66082f771b02473463311965d394c9a49c438fc37cc8ca07c7ef4",
    "kernel/frozen": "8051c57405253480ec9020ef9a6a3499b1b26328fa86c69f918923226e234a5d",
}


def _start(name: str, cache: Path | None) -> subprocess.Popen:
    """The probe under setting ``name``; ``cache`` None: the suite's own numba cache."""
    env = {key: value for key, value in os.environ.items()
           if key not in ("GLIBC_TUNABLES", "NUMBA_CPU_NAME", "NPY_DISABLE_CPU_FEATURES",
                          "OPENBLAS_CORETYPE")}
    env.update(SETTINGS[name], OPENBLAS_NUM_THREADS="1")
    if cache is not None:
        env["NUMBA_CACHE_DIR"] = str(cache)
    return subprocess.Popen([sys.executable, str(PROBE), EPISODES], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _collect(procs: dict[str, subprocess.Popen], out: dict) -> None:
    try:
        for name, proc in procs.items():
            stdout, stderr = proc.communicate(timeout=1200)
            assert proc.returncode == 0, (name, stderr[-2000:])
            out[name] = json.loads(stdout.strip().splitlines()[-1])
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="module")
def digests(tmp_path_factory):
    root = tmp_path_factory.mktemp("cpu-dispatch")
    # numba keys its cache by the target CPU too, so the default's entries are never the
    # generic one's; the generic one still gets a folder of its own, to leave the suite's
    # cache as the suite made it
    caches = {"default": None, "numba for a generic x86-64": root / "numba-generic"}
    out: dict = {}
    _collect({name: _start(name, caches[name]) for name in COMPILES}, out)
    _collect({name: _start(name, caches["default"]) for name in SETTINGS
              if name not in COMPILES}, out)
    return out


@pytest.mark.timeout(1500)
def test_every_cpu_dispatch_setting_gives_the_same_bits(digests):
    reference = digests["default"]
    assert set(reference) == set(GOLDEN)
    for name, got in digests.items():
        differ = sorted(key for key in reference if got[key] != reference[key])
        assert not differ, f"{name}: {differ} differ from the default setting"


@pytest.mark.timeout(1500)
def test_digests_are_the_golden_ones(digests):
    assert digests["default"] == GOLDEN
