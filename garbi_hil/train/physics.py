"""``garbi_hil.core.vehicle``'s physics inside compiled code: the very same functions.

Importing this module registers the vehicle model's plain-float functions with numba as
their own implementations (as ``garbi_hil.train.portable`` does for ``portable_math``), so
the kernel, ``fastmodel`` and the Gymnasium env call ``vehicle.substep(...)`` and
``vehicle.allocate_thrust(...)`` exactly as the pure core's ``step`` does, and there is
no second copy of any equation. They are compiled as functions of their own and left to
LLVM to inline: numba's IR inlining (``inline="always"``) of them made the kernel's compile
2.5 times longer (125 against 49 CPU-seconds from an empty cache). Compiled as they are,
the kernel runs at 0.99 of its speed before this module on 32 lanes
(``bench.kernel_versions --baseline 5a23a2b --runs 32``) and 0.94 on a run alone
(``--runs 1``), with the same bits; measured on a 2-vCPU AMD EPYC, 2026-12-22.

One primitive is compiled differently: the Taylor series' divisions by 720 and 5040
(``vehicle._over_720`` and ``_over_5040``) become ``intrinsics.div_exact``, three FMA-unit
operations that give the correctly rounded quotient, the same bits as the division, which
was the bottleneck of the physics loop.
"""

from __future__ import annotations

from numba.extending import overload

from garbi_hil.core import vehicle
from garbi_hil.train import portable
from garbi_hil.train.intrinsics import INV_720, INV_5040, div_exact

SHARED = (vehicle.clip_unit, vehicle.allocate_thrust, vehicle.small_turn_cos_sin,
          vehicle.rotate, vehicle.substep)
"""The core's functions compiled as they are."""


def _register() -> None:
    for fn in SHARED:
        overload(fn)(portable.implementation_of(fn))

    @overload(vehicle._over_720, inline="always")
    def _over_720(x):
        return lambda x: div_exact(x, 720.0, INV_720)

    @overload(vehicle._over_5040, inline="always")
    def _over_5040(x):
        return lambda x: div_exact(x, 5040.0, INV_5040)


_register()
