"""``garbi_hil.core.portable_math`` inside compiled code: the very same functions.

Importing this module registers every function of ``portable_math`` with numba as its
own implementation (an ``overload`` whose body is the plain Python function), so compiled
code calls ``portable_math.exp(x)`` exactly as the pure core does, and numba compiles the
helpers they call in turn. There is no second copy of any formula: the trainer and the
reference compute the same operations in the same order, and with no fastmath numba emits
them one IEEE operation each (no fused multiply-add), which is what makes the kernel's bits
the same on every x86-64 CPU. Inlined into the caller (numba's IR inlining), so that the
lane loops around them can vectorise.
"""

from __future__ import annotations

import functools
import inspect
import warnings

from numba.core.errors import NumbaIRAssumptionWarning
from numba.extending import overload

from garbi_hil.core import portable_math


def implementation_of(fn):
    """An ``overload`` typer whose implementation is ``fn`` itself."""
    @functools.wraps(fn)  # the same signature, which numba checks
    def typer(*args):
        return fn
    return typer


def _register() -> tuple[str, ...]:
    names = []
    for name, fn in vars(portable_math).items():
        if inspect.isfunction(fn) and fn.__module__ == portable_math.__name__:
            overload(fn, inline="always")(implementation_of(fn))
            names.append(name)
    return tuple(names)


REGISTERED = _register()
# numba's IR inliner reports the conditional expressions of inlined bodies as variables
# "not in scope" (a pedantic check of its own SSA pass); the compiled code is right, as
# tests/core/test_portable_math.py and the kernel-against-core tests check bit for bit.
warnings.filterwarnings("ignore", category=NumbaIRAssumptionWarning)
