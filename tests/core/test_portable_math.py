"""garbi_hil.core.portable_math: its constants, its accuracy against the C library on the
ranges the model uses, its special values, and the same bits compiled as in CPython."""

from __future__ import annotations

import math
from decimal import Decimal, getcontext

import numba as nb
import numpy as np
import pytest

from garbi_hil.core import portable_math as pm
from garbi_hil.train import portable  # noqa: F401 (registers portable_math with numba)

getcontext().prec = 60
PI = Decimal("3.14159265358979323846264338327950288419716939937510582097494459")


def _atan_decimal(x: Decimal) -> Decimal:
    total, term, n, x2 = Decimal(0), x, 0, x * x
    while abs(term) > Decimal(10) ** -55:
        total += term / (2 * n + 1) * (-1 if n % 2 else 1)
        term *= x2
        n += 1
    return total


def _ln2_decimal() -> Decimal:  # 2 atanh(1/3)
    x, total, term, n = Decimal(1) / 3, Decimal(0), Decimal(1) / 3, 0
    while term > Decimal(10) ** -55:
        total += term / (2 * n + 1)
        term *= x * x
        n += 1
    return 2 * total


def _trailing_zero_bits(x: float) -> int:
    mantissa = int.from_bytes(np.float64(x).tobytes(), "little") & ((1 << 52) - 1)
    return (mantissa & -mantissa).bit_length() - 1 if mantissa else 52


def test_split_constants_carry_their_value_and_make_exact_products():
    ln2 = _ln2_decimal()
    assert abs(Decimal(pm.LN2_HI) + Decimal(pm.LN2_LO) - ln2) < Decimal(10) ** -25
    assert _trailing_zero_bits(pm.LN2_HI) >= 11  # k * LN2_HI exact for |k| < 2^11
    pio2 = Decimal(pm.PIO2_1) + Decimal(pm.PIO2_2) + Decimal(pm.PIO2_3)
    assert abs(pio2 - PI / 2) < Decimal(10) ** -36
    assert min(_trailing_zero_bits(pm.PIO2_1), _trailing_zero_bits(pm.PIO2_2)) >= 20
    assert pm.CODY_WAITE_MAX * pm.TWO_OVER_PI < 2 ** 20  # so n * PIO2_1, n * PIO2_2 exact
    for hi, lo, exact in ((pm.PI_HI, pm.PI_LO, PI), (pm.PIO2_HI, pm.PIO2_LO, PI / 2)):
        assert abs(Decimal(hi) + Decimal(lo) - exact) < Decimal(10) ** -31
    for j in range(9):
        exact = PI / 4 if j == 8 else _atan_decimal(Decimal(j) / 8)
        assert abs(Decimal(pm.ATAN_HI[j]) + Decimal(pm.ATAN_LO[j]) - exact) < Decimal(10) ** -32
    assert all(pm.POW2[k + 1074] == math.ldexp(1.0, k) for k in range(-1074, 1024))


def _ulps(got: np.ndarray, want: np.ndarray) -> float:
    spacing = np.spacing(np.abs(want))
    return float(np.max(np.where(got == want, 0.0, np.abs(got - want) / spacing)))


rng = np.random.default_rng(0)
N = 20_000
RANGES = {
    # name: (arity, samples, worst error in ulp of the C library's result)
    "exp": (1, [rng.uniform(-745.0, 709.7, N), rng.uniform(-40.0, 0.0, N),
                rng.uniform(-1e-3, 1e-3, N)], 1),
    "expm1": (1, [rng.uniform(-40.0, 709.0, N), rng.uniform(-2.0, 2.0, N),
                  rng.uniform(-1e-6, 1e-6, N)], 2),
    "tanh": (1, [rng.normal(0.0, 3.0, N), rng.uniform(-25.0, 25.0, N),
                 rng.uniform(-1e-4, 1e-4, N)], 3),
    "log": (1, [np.exp(rng.uniform(-700.0, 700.0, N)), rng.uniform(1e-300, 1.0, N),
                1.0 + rng.uniform(-1e-3, 1e-3, N), np.array([5e-324, 1e-310, 1.0, 0.5])], 1),
    "sin": (1, [rng.uniform(-7.0, 7.0, N), rng.uniform(-0.1, 0.1, N),
                rng.uniform(-1e5, 1e5, N)], 2),
    "cos": (1, [rng.uniform(-7.0, 7.0, N), rng.uniform(-0.1, 0.1, N),
                rng.uniform(-1e5, 1e5, N)], 2),
    "tan": (1, [rng.uniform(-1.5, 1.5, N), rng.uniform(-7.0, 7.0, N)], 3),
    "atan": (1, [rng.uniform(-2.0, 2.0, N), rng.normal(0.0, 100.0, N),
                 rng.uniform(-1e-3, 1e-3, N)], 2),
    "asin": (1, [rng.uniform(-1.0, 1.0, N), rng.uniform(0.0, 0.2, N),
                 1.0 - rng.uniform(0.0, 1e-6, N)], 3),
    "atan2": (2, [(rng.normal(0.0, 3.0, N), rng.normal(0.0, 3.0, N)),
                  (rng.normal(0.0, 3.0, N), rng.uniform(0.0, 10.0, N))], 2),
}


def _compiled(name: str, arity: int):
    fn = getattr(pm, name)
    if arity == 1:
        @nb.njit
        def run(x):
            out = np.empty_like(x)
            for i in range(x.size):
                out[i] = fn(x[i])
            return out
    else:
        @nb.njit
        def run(y, x):
            out = np.empty_like(x)
            for i in range(x.size):
                out[i] = fn(y[i], x[i])
            return out
    return run


@pytest.mark.parametrize("name", sorted(RANGES))
def test_accuracy_against_the_c_library_and_compiled_equals_python(name):
    arity, samples, worst = RANGES[name]
    fn, ref, run = getattr(pm, name), getattr(math, name), _compiled(name, arity)
    for args in samples:
        args = (args,) if arity == 1 else args
        python = np.array([fn(*a) for a in zip(*args, strict=True)])
        want = np.array([ref(*a) for a in zip(*args, strict=True)])
        assert _ulps(python, want) <= worst, name
        compiled = run(*args)
        assert np.array_equal(compiled.view(np.int64), python.view(np.int64)), name


def _same(a: float, b: float) -> bool:
    return (a != a and b != b) or (a == b and math.copysign(1.0, a) == math.copysign(1.0, b))


C99 = {"exp": np.exp, "expm1": np.expm1, "tanh": np.tanh, "log": np.log, "sin": np.sin,
       "cos": np.cos, "tan": np.tan, "atan": np.arctan, "asin": np.arcsin}
"""C99's results for special values (math raises where C returns inf or NaN)."""


@pytest.mark.parametrize("name", sorted(C99))
def test_special_values_are_c99s(name):
    with np.errstate(all="ignore"):
        for x in (0.0, -0.0, math.inf, -math.inf, math.nan, 1e-320, -1e-320, 800.0, -800.0,
                  2.0, -2.0, 1e-17, -1e-17):
            assert _same(getattr(pm, name)(x), float(C99[name](x))), (name, x)


def test_atan2_special_values_are_c99s():
    values = (0.0, -0.0, 1.0, -1.0, math.inf, -math.inf, math.nan)
    for y in values:
        for x in values:
            assert _same(pm.atan2(y, x), math.atan2(y, x)), (y, x)


def test_results_are_python_floats():
    """NumPy scalars would leak into the core's results (np.bool_ from their comparisons
    is not JSON serialisable: the emulator's state messages once failed on it)."""
    for name in C99:
        assert type(getattr(pm, name)(0.7)) is float, name
    assert type(pm.atan2(0.3, -0.5)) is float
