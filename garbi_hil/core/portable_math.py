"""Elementary functions from IEEE basic operations only: the same bits on every CPU.

The C library's exp, log, sin, atan2, ... are chosen at load time by the CPU they run on
(glibc dispatches to FMA or SSE2 variants that differ in the last bit), NumPy's
transcendentals have their own SIMD paths per instruction set, and BLAS kernels sum in
CPU-dependent order. A training run repeats billions of these calls, so one different last
bit changes its result. The functions here use only +, -, *, /, sqrt and comparisons in a
fixed order, plus exact scaling by powers of two (a table lookup and one multiplication),
so every IEEE-754 double machine computes the same bits, in CPython and in numba alike:
they are plain Python functions, and the compiled trainer compiles these very functions
(``garbi_hil.train.kernel`` wraps them with ``njit(inline="always")``). numba does not
contract a * b + c into a fused multiply-add without fastmath, which the trainer never uses.

Accuracy (``tests/core/test_portable_math.py`` measures it against the C library on the ranges
the model uses, and checks C99's special values): within 1 ulp of glibc for exp and log,
2 ulp for expm1, sin, cos, atan and atan2, 3 ulp for tanh, tan and asin. The range
reductions, all with constants split so that the products with the reduction count are
exact:

- exp, expm1: x = k ln2 + r, |r| <= ln2 / 2 (ln2 in two parts, k ln2_hi exact for
  |k| < 2^11), then the Taylor series of degree 13 (truncation below 0.05 ulp), scaled by 2^k;
- log: x = 2^k m with m in (sqrt(2)/2, sqrt(2)], f = m - 1 (exact), s = f / (2 + f), and
  log(1 + f) = f - s (f - R(s^2)) with the series of 2 atanh(s) to s^21;
- sin, cos, tan: x = n pi/2 + r, |r| <= pi/4, pi/2 in three parts (Cody-Waite, n pi/2
  products exact for |n| < 2^20, i.e. |x| < 1.6e6; beyond, the argument is first reduced
  modulo the double nearest 2 pi, exactly: deterministic but not accurate), then Taylor
  series to r^18;
- atan: 1/|x| beyond 1, then the nearest of the points j/8 (j = 0..8) with
  atan(y) = atan(j/8) + atan((y - j/8) / (1 + y j/8)), |t| <= 1/16, series to t^15;
- atan2 and asin from atan; asin(x) = atan2(x, sqrt((1 - x)(1 + x))).
"""

from __future__ import annotations

import math

import numpy as np

POW2 = np.array([math.ldexp(1.0, k) for k in range(-1074, 1024)])
"""2^k at index k + 1074, for k in [-1074, 1023]: every power of two there is a double of."""
_POW2_BIAS = 1074


def pow2(k):
    """2.0 ** k for an integer -1074 <= k <= 1023, exactly (a Python float in CPython)."""
    return float(POW2[k + _POW2_BIAS])


INF = math.inf
NAN = math.nan
LN2_HI = float.fromhex("0x1.62e42fee00000p-1")   # ln 2 to 32 bits: k * LN2_HI is exact
LN2_LO = float.fromhex("0x1.a39ef35793c76p-33")  # ln 2 - LN2_HI
INV_LN2 = float.fromhex("0x1.71547652b82fep+0")
ROUND_SHIFT = 6755399441055744.0
"""1.5 * 2^52: (x + ROUND_SHIFT) - ROUND_SHIFT rounds |x| < 2^51 to the nearest integer."""
EXP_MAX = 709.782712893384      # exp overflows above
EXP_MIN = -745.1332191019412    # exp underflows to 0 below
EXPM1_MIN = -38.0               # expm1 = -1 below (exp(x) < half an ulp of 1)
SQRT2 = float.fromhex("0x1.6a09e667f3bcdp+0")
PI_HI = float.fromhex("0x1.921fb54442d18p+1")
PI_LO = float.fromhex("0x1.1a62633145c07p-53")
PIO2_HI = float.fromhex("0x1.921fb54442d18p+0")
PIO2_LO = float.fromhex("0x1.1a62633145c07p-54")
PIO4_HI = float.fromhex("0x1.921fb54442d18p-1")
PIO2_1 = float.fromhex("0x1.921fb54400000p+0")   # pi/2 to 33 bits
PIO2_2 = float.fromhex("0x1.0b4611a600000p-34")  # the next 33 bits
PIO2_3 = float.fromhex("0x1.3198a2e037073p-69")  # the rest
TWO_OVER_PI = float.fromhex("0x1.45f306dc9c883p-1")
TWO_PI = 2.0 * PI_HI
TINY = 2.0 ** -54
"""Below this |x|, expm1, sin, tan and atan round to x itself."""
CODY_WAITE_MAX = 1.6e6
"""|x| below which n = round(x 2/pi) < 2^20, so that n * PIO2_1 and n * PIO2_2 are exact."""

# atan(j / 8) for j = 0..8, in two parts (the sum carries ~107 bits).
ATAN_HI = (0.0,
           float.fromhex("0x1.fd5ba9aac2f6ep-4"), float.fromhex("0x1.f5b75f92c80ddp-3"),
           float.fromhex("0x1.6f61941e4def1p-2"), float.fromhex("0x1.dac670561bb4fp-2"),
           float.fromhex("0x1.1e00babdefeb4p-1"), float.fromhex("0x1.4978fa3269ee1p-1"),
           float.fromhex("0x1.700a7c5784634p-1"), PIO4_HI)
ATAN_LO = (0.0,
           float.fromhex("-0x1.cd37686760c17p-59"), float.fromhex("0x1.8ab6e3cf7afbdp-57"),
           float.fromhex("-0x1.c63aae6f6e918p-56"), float.fromhex("0x1.a2b7f222f65e2p-56"),
           float.fromhex("-0x1.928df287a668fp-58"), float.fromhex("0x1.2419a87f2a458p-56"),
           float.fromhex("-0x1.8c34d25aadef6p-56"), float.fromhex("0x1.1a62633145c07p-55"))
ATAN_HI_TABLE = np.array(ATAN_HI)
ATAN_LO_TABLE = np.array(ATAN_LO)


# Taylor coefficients, each the double nearest its exact value (int / int is correctly
# rounded in Python).
F2, F3, F4, F5, F6, F7, F8, F9, F10, F11, F12, F13 = (1 / math.factorial(n)
                                                       for n in range(2, 14))
F14, F15, F16, F17, F18 = (1 / math.factorial(n) for n in range(14, 19))
# 2 / (2n + 1), the series of 2 atanh(s) / s - 2 in z = s^2.
L1, L2, L3, L4, L5, L6, L7, L8, L9, L10 = (2 / (2 * n + 1) for n in range(1, 11))
# 1 / (2n + 1), the series of atan(t) / t - 1 in z = t^2 (alternating signs below).
A1, A2, A3, A4, A5, A6, A7 = (1 / (2 * n + 1) for n in range(1, 8))


def _exp_reduce(x):
    """(k, r) with x = k ln2 + r, |r| <= ~ln2 / 2, for EXP_MIN <= x <= EXP_MAX; k a float."""
    k = (x * INV_LN2 + ROUND_SHIFT) - ROUND_SHIFT
    return k, (x - k * LN2_HI) - k * LN2_LO


def _expm1_series(r):
    """exp(r) - 1 for |r| <= 0.35, Taylor to r^13."""
    q = F2 + r * (F3 + r * (F4 + r * (F5 + r * (F6 + r * (F7 + r * (
        F8 + r * (F9 + r * (F10 + r * (F11 + r * (F12 + r * F13))))))))))
    return r + (r * r) * q


def _scale(p, k):
    """p * 2^k for a float integer k in [-1080, 1024], p in [0.5, 2]: exact where the
    result is normal, one rounding where it is subnormal."""
    ki = int(k)
    if ki < -1021:
        return (p * pow2(ki + 54)) * pow2(-54)
    if ki > 1022:
        return (p * 2.0) * pow2(ki - 1)
    return p * pow2(ki)


def exp(x):
    """e^x."""
    if x != x:
        return x
    if x > EXP_MAX:
        return INF
    if x < EXP_MIN:
        return 0.0
    k, r = _exp_reduce(x)
    return _scale(1.0 + _expm1_series(r), k)


def expm1(x):
    """e^x - 1, accurate near 0."""
    if x != x:
        return x
    if x > EXP_MAX:
        return INF
    if x < EXPM1_MIN:
        return -1.0
    if abs(x) < TINY:  # x + x^2/2 rounds to x (and -0.0 stays -0.0)
        return x
    k, r = _exp_reduce(x)
    e = _expm1_series(r)
    if k == 0.0:
        return e
    if k > 56.0:
        return _scale(1.0 + e, k)
    two = pow2(int(k))
    return two * e + (two - 1.0)  # 2^k (1 + e) - 1: the product and 2^k - 1 are exact


TANH_SMALL, TANH_ONE = 2.0 ** -55, 22.0


def tanh(x):
    """tanh from expm1 (fdlibm's formula): 1 - 2 / (t + 2) with t = expm1(2|x|) for
    |x| >= 1, -t / (t + 2) with t = expm1(-2|x|) below, with the sign of x."""
    if x != x:
        return x
    a = abs(x)
    if a < TANH_SMALL:
        return x
    if a >= TANH_ONE:
        z = 1.0
    elif a >= 1.0:
        z = 1.0 - 2.0 / (expm1(2.0 * a) + 2.0)
    else:
        t = expm1(-2.0 * a)
        z = -t / (t + 2.0)
    if x < 0.0:
        z = -z
    return z


def log(x):
    """Natural logarithm."""
    if x != x:
        return x
    if x == 0.0:
        return -INF
    if x < 0.0:
        return NAN
    if x == INF:
        return x
    k = 0
    if x < 2.2250738585072014e-308:  # subnormal: make it normal first
        x = x * 18014398509481984.0  # 2^54
        k = -54
    # the exponent e with 2^e <= x < 2^(e + 1), by bisection on the table
    e = -1022
    for step in (1024, 512, 256, 128, 64, 32, 16, 8, 4, 2, 1):
        if e + step <= 1023 and x >= pow2(e + step):
            e += step
    m = x * pow2(-e)  # in [1, 2), exactly
    if m > SQRT2:
        m = 0.5 * m
        e += 1
    k += e
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    r = z * (L1 + z * (L2 + z * (L3 + z * (L4 + z * (L5 + z * (L6 + z * (
        L7 + z * (L8 + z * (L9 + z * L10)))))))))
    hfsq = 0.5 * f * f
    kf = float(k)
    return kf * LN2_HI - ((hfsq - (s * (hfsq + r) + kf * LN2_LO)) - f)


def _sin_series(r, z):
    """sin(r) for |r| <= pi/4, z = r^2: Taylor to r^17."""
    q = -F3 + z * (F5 + z * (-F7 + z * (F9 + z * (-F11 + z * (F13 + z * (-F15 + z * F17))))))
    return r + (r * z) * q


def _cos_series(z):
    """cos(r) for |r| <= pi/4 from z = r^2: Taylor to r^18, 1 - z/2 with its rounding
    error recovered (1 - w - z/2 is exact)."""
    q = F4 + z * (-F6 + z * (F8 + z * (-F10 + z * (F12 + z * (-F14 + z * (F16 - z * F18))))))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + (z * z) * q)


def _quadrant(x):
    """(n mod 4, r) with x = n pi/2 + r, |r| <= ~pi/4, for finite x."""
    if not abs(x) < CODY_WAITE_MAX:
        x = x % TWO_PI  # an exact remainder: deterministic, not accurate
    n = (x * TWO_OVER_PI + ROUND_SHIFT) - ROUND_SHIFT
    r = ((x - n * PIO2_1) - n * PIO2_2) - n * PIO2_3
    return int(n) & 3, r


def sin(x):
    if not abs(x) < INF:
        return x - x  # NaN for inf and NaN
    if abs(x) < TINY:
        return x
    q, r = _quadrant(x)
    z = r * r
    if (q & 1) == 0:
        v = _sin_series(r, z)
    else:
        v = _cos_series(z)
    if q >= 2:
        v = -v
    return v


def cos(x):
    if not abs(x) < INF:
        return x - x
    q, r = _quadrant(x)
    z = r * r
    if (q & 1) == 0:
        v = _cos_series(z)
    else:
        v = _sin_series(r, z)
    if ((q + 1) & 2) != 0:  # q = 1 or 2
        v = -v
    return v


def sin_cos(x):
    """(sin x, cos x) with one range reduction."""
    if not abs(x) < INF:
        return x - x, x - x
    q, r = _quadrant(x)
    z = r * r
    s, c = _sin_series(r, z), _cos_series(z)
    if q == 0:
        return s, c
    if q == 1:
        return c, -s
    if q == 2:
        return -s, -c
    return -c, s


def tan(x):
    if not abs(x) < INF:
        return x - x
    if abs(x) < TINY:
        return x
    q, r = _quadrant(x)
    z = r * r
    s, c = _sin_series(r, z), _cos_series(z)
    if (q & 1) == 0:
        return s / c
    return -c / s


def _atan_unit(y):
    """atan(y) for 0 <= y <= 1."""
    j = int(y * 8.0 + 0.5)
    b = 0.125 * j
    t = (y - b) / (1.0 + b * y)  # y - b is exact (Sterbenz) for j >= 1
    z = t * t
    q = -A1 + z * (A2 + z * (-A3 + z * (A4 + z * (-A5 + z * (A6 - z * A7)))))
    return float(ATAN_HI_TABLE[j]) + ((t + (t * z) * q) + float(ATAN_LO_TABLE[j]))


def atan(x):
    if x != x:
        return x
    a = abs(x)
    if a < TINY:
        return x
    if a == INF:
        v = PIO2_HI
    elif a > 1.0:
        v = (PIO2_HI - _atan_unit(1.0 / a)) + PIO2_LO
    else:
        v = _atan_unit(a)
    if x < 0.0:
        v = -v
    return v


def atan2(y, x):
    """The angle of (x, y) in [-pi, pi], with the C library's signed zeros and infinities."""
    if x != x or y != y:
        return x + y
    negative_y = math.copysign(1.0, y) < 0.0  # also -0.0
    negative_x = math.copysign(1.0, x) < 0.0
    ay, ax = abs(y), abs(x)
    if ay == 0.0:
        v = 0.0
        if negative_x:
            v = PI_HI
    elif ax == 0.0:
        v = PIO2_HI
    elif ax == INF:
        if ay == INF:
            v = PIO4_HI
            if negative_x:
                v = 3.0 * PIO4_HI
        else:
            v = 0.0
            if negative_x:
                v = PI_HI
    elif ay == INF:
        v = PIO2_HI
    else:
        ratio = ay / ax
        if ratio > 1.0:
            v = (PIO2_HI - _atan_unit(ax / ay)) + PIO2_LO
        else:
            v = _atan_unit(ratio)
        if negative_x:
            v = (PI_HI - v) + PI_LO
    if negative_y:
        v = -v
    return v


def asin(x):
    if not abs(x) <= 1.0:
        return NAN
    a = abs(x)
    return atan2(x, math.sqrt((1.0 - a) * (1.0 + a)))
