"""NumPy's legacy ``RandomState`` stream (MT19937), one generator per lane of the kernel.

A re-implementation of the seeding (Knuth's init_genrand, as NumPy's ``mt19937_seed``),
the twist, the tempering and ``random_sample``'s 53-bit doubles, so that a lane of
``garbi_hil.train.kernel`` consumes exactly the uniforms a single seeded run of the pure
core would, in the same order. State words are kept as uint32 in
``mt[lane * MT_N : (lane + 1) * MT_N]`` and the read position in ``pos[lane]`` (MT_N =
exhausted, twist before the next word). ``tests/train/test_trainer.py`` checks the stream
against NumPy's bit for bit.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from garbi_hil.core import portable_math as pm
from garbi_hil.train import portable  # noqa: F401 (portable_math in compiled code)

MT_N, MT_M = 624, 397
_MT_UPPER, _MT_LOWER, _MT_MATRIX = 0x80000000, 0x7FFFFFFF, 0x9908B0DF


@nb.njit(cache=True, nogil=True, error_model="numpy")
def mt_seed(mt, pos, lane, seed):
    """``RandomState(seed)`` for a 32-bit seed (Knuth's init_genrand, as NumPy's
    ``mt19937_seed``)."""
    base = lane * MT_N
    s = np.int64(seed) & 0xFFFFFFFF
    mt[base] = s
    for i in range(1, MT_N):
        s = (1812433253 * (s ^ (s >> 30)) + i) & 0xFFFFFFFF
        mt[base + i] = s
    pos[lane] = MT_N


@nb.njit(cache=True, nogil=True, error_model="numpy")
def mt_twist(mt, base):
    for i in range(MT_N - MT_M):
        y = (np.int64(mt[base + i]) & _MT_UPPER) | (np.int64(mt[base + i + 1]) & _MT_LOWER)
        mt[base + i] = np.int64(mt[base + i + MT_M]) ^ (y >> 1) ^ (-(y & 1) & _MT_MATRIX)
    for i in range(MT_N - MT_M, MT_N - 1):
        y = (np.int64(mt[base + i]) & _MT_UPPER) | (np.int64(mt[base + i + 1]) & _MT_LOWER)
        mt[base + i] = (np.int64(mt[base + i + MT_M - MT_N]) ^ (y >> 1)
                        ^ (-(y & 1) & _MT_MATRIX))
    y = (np.int64(mt[base + MT_N - 1]) & _MT_UPPER) | (np.int64(mt[base]) & _MT_LOWER)
    mt[base + MT_N - 1] = np.int64(mt[base + MT_M - 1]) ^ (y >> 1) ^ (-(y & 1) & _MT_MATRIX)


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def mt_temper(w):
    y = np.int64(w)
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def mt_uniform(mt, pos, lane):
    """The lane's next ``random_sample()``: two 32-bit words, 27 + 26 bits, in [0, 1)."""
    p = pos[lane]
    base = lane * MT_N
    if p >= MT_N:
        mt_twist(mt, base)
        p = 0
    a = mt_temper(mt[base + p]) >> 5
    b = mt_temper(mt[base + p + 1]) >> 6
    pos[lane] = p + 2
    return (a * 67108864.0 + b) / 9007199254740992.0


@nb.njit(cache=True, nogil=True, inline="always", error_model="numpy")
def gaussian_pair(mt, pos, lane):
    u1 = 1.0 - mt_uniform(mt, pos, lane)
    u2 = mt_uniform(mt, pos, lane)
    radius = math.sqrt(-2.0 * pm.log(u1))
    return radius * pm.cos(2.0 * math.pi * u2), radius * pm.sin(2.0 * math.pi * u2)
