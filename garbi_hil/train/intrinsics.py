"""LLVM-level tools of the compiled trainer: a fused multiply-add, the exact division it
makes possible, and the vector-width hint.

None of them changes a lane's arithmetic: ``fma`` is only used inside ``div_exact``, whose
result is the correctly rounded quotient (proof in its docstring), and the width hint only
changes how many lanes one instruction handles.
"""

from __future__ import annotations

import numba as nb
from llvmlite import ir as llvm_ir
from numba.core import cgutils, types
from numba.extending import intrinsic


@intrinsic
def fma(typingctx, a, b, c):
    """a * b + c with one rounding (LLVM's llvm.fma; an FMA instruction where there is one)."""
    if not all(t == types.float64 for t in (a, b, c)):
        return None

    def codegen(context, builder, signature, args):
        d = llvm_ir.DoubleType()
        fn = cgutils.get_or_insert_function(builder.module, llvm_ir.FunctionType(d, [d, d, d]),
                                            "llvm.fma.f64")
        return builder.call(fn, args)

    return types.float64(types.float64, types.float64, types.float64), codegen


@intrinsic
def prefer_wide_vectors(typingctx):
    """Let LLVM vectorise the calling function with the widest registers there are (512-bit
    on AVX-512 machines). The x86 back end defaults to 256-bit vectors on such CPUs; the
    attribute only changes how many lanes one instruction handles, never the arithmetic of
    a lane. llvmlite's attribute set knows no key-value attributes, hence the set.add."""
    def codegen(context, builder, signature, args):
        try:
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        except TypeError:  # another llvmlite: keep its default width
            pass
        return context.get_dummy_value()

    return types.none(), codegen


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def div_exact(x, c, inv_c):
    """x / c, bit for bit, for c = 720 or 5040 and ``inv_c`` = 1.0 / c, in three FMA-unit
    operations instead of a division (which is the bottleneck of the physics loop).

    q = RN(x inv_c) is within 1.5 ulp of x / c; the residual r = x - c q is then a small
    multiple of 2^-48 (2^-49) relative to the binade, so the FMA computes it exactly, and
    RN(q + r inv_c) = RN(x / c + e) with |e| <= 1.5 * 2^-105 relative. x / c cannot lie
    that close to a rounding boundary: for x / c in [1, 2), x - c m (m a midpoint, an odd
    multiple of 2^-53) is an odd multiple of 2^-49 because c = 45 * 16 or 315 * 16, so
    |x / c - m| >= 2^-49 / c, far above e. Scaling by powers of two carries this to every
    binade as long as no intermediate is subnormal (x >= 2^-900 suffices). The series only
    uses it for x = turn^2 < 0.0025; below 2^-900 the quotient cannot change cos or sin
    (their correction terms vanish against 1), so the physics is exact for every x it sees.
    tests/train/test_trainer.py checks it against true division."""
    q = x * inv_c
    r = fma(-c, q, x)
    return fma(r, inv_c, q)


INV_720, INV_5040 = 1.0 / 720.0, 1.0 / 5040.0
"""``div_exact``'s ``inv_c`` for the Taylor series' two divisors."""
