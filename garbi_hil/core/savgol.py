"""Causal Savitzky-Golay first derivative, for uniform and irregular sample times.

The paper differentiates f_x and f_y with a first-order Savitzky-Golay filter. On the robot
the camera runs at 12.5 Hz while control runs at 10 Hz, so the filter must fit the samples
at their real timestamps: a least-squares polynomial of order ``polyorder`` through the last
``window`` samples, differentiated at the newest one. On uniform samples this is exactly
``scipy.signal.savgol_coeffs(window, polyorder, deriv=1, delta=dt, pos=window - 1,
use="dot")``.

The weights solve the least-squares problem by its normal equations, in plain floating
point with a fixed order of operations (no LAPACK, whose results depend on the CPU), so
the trainer's filter and the agent's are the same bits on every machine.
"""

from __future__ import annotations

from collections import deque

import numpy as np


def derivative_weights(times_s: np.ndarray, polyorder: int) -> np.ndarray:
    """Weights w with derivative = w @ values, for samples at ``times_s`` (oldest first),
    evaluated at the newest time."""
    t = np.asarray(times_s, dtype=float)
    order = min(polyorder, len(t) - 1)
    if order < 1:
        return np.zeros(len(t))
    newest = float(t[-1])
    tau = [float(v) - newest for v in t]
    scale = max(max(abs(v) for v in tau), 1e-12)
    # Fit in scaled time for conditioning; d/dt of c1 * (tau / scale) is c1 / scale.
    x = [v / scale for v in tau]
    return np.array(_slope_row(x, order)) / scale


def _slope_row(x: list[float], order: int) -> list[float]:
    """Row 1 of the pseudo-inverse of the Vandermonde matrix [x_k^a], a = 0..order: the
    weights of the fitted polynomial's linear coefficient. It is (G^-1 e_1)^T V^T with the
    Gram matrix G = V^T V, solved by Gauss-Jordan elimination with partial pivoting."""
    m = order + 1
    powers = [[1.0] * len(x)]
    for _ in range(2 * order):
        powers.append([p * v for p, v in zip(powers[-1], x, strict=True)])
    sums = []
    for row in powers:
        acc = 0.0
        for p in row:
            acc += p
        sums.append(acc)
    # the augmented system [G | e_1]
    system = [[sums[a + b] for b in range(m)] + [1.0 if a == 1 else 0.0] for a in range(m)]
    for col in range(m):
        pivot = max(range(col, m), key=lambda r: abs(system[r][col]))
        system[col], system[pivot] = system[pivot], system[col]
        lead = system[col][col]
        system[col] = [v / lead for v in system[col]]
        for r in range(m):
            if r != col and system[r][col] != 0.0:
                factor = system[r][col]
                system[r] = [v - factor * w for v, w in zip(system[r], system[col], strict=True)]
    coeffs = [system[a][m] for a in range(m)]
    weights = []
    for k in range(len(x)):
        acc = 0.0
        for a in range(m):
            acc += coeffs[a] * powers[a][k]
        weights.append(acc)
    return weights


def uniform_weights(window: int, polyorder: int, dt_s: float) -> np.ndarray:
    """Weights for ``window`` samples spaced ``dt_s`` apart (oldest first)."""
    return derivative_weights(np.arange(window, dtype=float) * dt_s, polyorder)


class StreamingDerivative:
    """Derivative of a vector signal over a sliding window of timestamped samples.

    ``reset`` pads the history with the first sample at the nominal spacing, so a signal
    that starts at rest reports a zero derivative, and the first ``window`` outputs match
    between the fast trainer (uniform) and the onboard agent (timestamped frames).
    """

    def __init__(self, window: int, polyorder: int, nominal_dt_s: float):
        if window < 2:
            raise ValueError("Savitzky-Golay window must hold at least 2 samples")
        if not 1 <= polyorder < window:
            raise ValueError("Savitzky-Golay polyorder must be >= 1 and < window")
        self.window = window
        self.polyorder = polyorder
        self.nominal_dt_s = nominal_dt_s
        self._times: deque[float] = deque(maxlen=window)
        self._values: deque[np.ndarray] = deque(maxlen=window)
        self._uniform = uniform_weights(window, polyorder, nominal_dt_s)

    def reset(self, time_s: float, value) -> np.ndarray:
        value = np.asarray(value, dtype=float)
        self._times.clear()
        self._values.clear()
        for k in range(self.window - 1, -1, -1):
            self._times.append(time_s - k * self.nominal_dt_s)
            self._values.append(value.copy())
        return np.zeros_like(value)

    def push(self, time_s: float, value) -> np.ndarray:
        """Add a sample and return the derivative at it (units per second)."""
        if self._times and time_s <= self._times[-1]:
            raise ValueError("sample times must increase")
        self._times.append(float(time_s))
        self._values.append(np.asarray(value, dtype=float))
        times = np.fromiter(self._times, dtype=float, count=len(self._times))
        weights = derivative_weights(times, self.polyorder).tolist()
        rows = [v.tolist() for v in self._values]
        out = []
        for j in range(len(rows[0])):
            acc = 0.0  # summed oldest first, as the trainer does
            for w, row in zip(weights, rows, strict=True):
                acc += w * row[j]
            out.append(acc)
        return np.array(out)
