"""The paper's stochastic policy: a 4-3-4 MLP (tanh hidden, linear outputs) and a softmax.

The parameters live in one flat vector theta, as in Algorithm 1, laid out as
[W1 (hidden x inputs, row-major), b1, W2 (outputs x hidden, row-major), b2]. The gradient of
log pi follows the paper's backpropagation of the soft-max error (eqs. 3-7):

    e_j      = d_j - Pr_j                       (5)   d = one-hot of the chosen action
    delta^o  = e                                (6)   linear output units
    delta^h  = (1 - h^2) * (W2^T delta^o)       (7)   tanh hidden units
    grad     = delta (x) layer input            (3)

Every sum runs in a fixed order (bias first, then inputs in order), with no BLAS and
``portable_math``'s tanh, exp and log, so the probabilities and gradients are the same bits
on every CPU and equal the compiled trainer's, which sums in the same order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from garbi_hil.core import portable_math as pm


@dataclass(frozen=True)
class PolicyShape:
    n_inputs: int = 4
    n_hidden: int = 3
    n_outputs: int = 4

    @property
    def n_params(self) -> int:
        return (self.n_hidden * self.n_inputs + self.n_hidden
                + self.n_outputs * self.n_hidden + self.n_outputs)

    def slices(self) -> dict[str, tuple[slice, tuple[int, ...]]]:
        i, h, o = self.n_inputs, self.n_hidden, self.n_outputs
        bounds = {"w1": (h, i), "b1": (h,), "w2": (o, h), "b2": (o,)}
        out, start = {}, 0
        for name, shape in bounds.items():
            size = math.prod(shape)
            out[name] = (slice(start, start + size), shape)
            start += size
        return out


def unpack(theta: np.ndarray, shape: PolicyShape) -> dict[str, np.ndarray]:
    """Views of the layer arrays inside ``theta`` (writing to them writes theta)."""
    return {name: theta[sl].reshape(dims) for name, (sl, dims) in shape.slices().items()}


def pack(layers: dict[str, np.ndarray], shape: PolicyShape) -> np.ndarray:
    theta = np.empty(shape.n_params)
    for name, (sl, dims) in shape.slices().items():
        arr = np.asarray(layers[name], dtype=float)
        if arr.shape != dims:
            raise ValueError(f"layer {name} has shape {arr.shape}, expected {dims}")
        theta[sl] = arr.ravel()
    return theta


def initial_theta(rng: np.random.Generator | np.random.RandomState, shape: PolicyShape,
                  scale: float = 0.1) -> np.ndarray:
    """Uniform in +-scale (docs/task.md: small weights give a near-uniform first policy)."""
    return (rng.random(shape.n_params) * 2.0 - 1.0) * scale


def _softmax(logits: list[float]) -> list[float]:
    top = max(logits)
    exps = [pm.exp(v - top) for v in logits]
    norm = 0.0
    for e in exps:
        norm += e
    return [e / norm for e in exps]


def softmax(logits: np.ndarray) -> np.ndarray:
    return np.array(_softmax([float(v) for v in logits]))


def _layer(weights: list[float], bias: list[float], x: list[float]) -> list[float]:
    """bias + W x, W row-major; each output summed from its bias, inputs in order."""
    n = len(x)
    out = []
    for j, acc in enumerate(bias):
        row = j * n
        for i in range(n):
            acc += weights[row + i] * x[i]
        out.append(acc)
    return out


def forward(theta: np.ndarray, obs: np.ndarray,
            shape: PolicyShape) -> tuple[np.ndarray, np.ndarray]:
    """Action probabilities and hidden activations for one (already scaled) observation."""
    th = np.asarray(theta, dtype=float).tolist()
    x = np.asarray(obs, dtype=float).tolist()
    i, h, o = shape.n_inputs, shape.n_hidden, shape.n_outputs
    b1, w2 = h * i, h * i + h
    b2 = w2 + o * h
    hidden = [pm.tanh(v) for v in _layer(th[:b1], th[b1:w2], x)]
    logits = _layer(th[w2:b2], th[b2:b2 + o], hidden)
    return np.array(_softmax(logits)), np.array(hidden)


def sample_action(probs: np.ndarray, uniform: float) -> int:
    """Inverse-CDF draw: the first action whose cumulative probability exceeds ``uniform``.

    Taking the uniform number as an argument keeps the draw reproducible and lets the
    compiled kernel consume exactly the same random stream."""
    cumulative = 0.0
    for action, p in enumerate(probs):
        cumulative += p
        if uniform < cumulative:
            return action
    return len(probs) - 1


def greedy_action(probs: np.ndarray) -> int:
    return int(np.argmax(probs))


def grad_log_prob(theta: np.ndarray, obs: np.ndarray, action: int, shape: PolicyShape,
                  probs: np.ndarray | None = None, hidden: np.ndarray | None = None) -> np.ndarray:
    """d log pi(action | obs) / d theta, by the paper's eqs. 3-7."""
    if probs is None or hidden is None:
        probs, hidden = forward(theta, obs, shape)
    delta_out = -probs.copy()
    delta_out[action] += 1.0
    return backpropagate(theta, delta_out, hidden, obs, shape)


def backpropagate(theta: np.ndarray, delta_out: np.ndarray, hidden: np.ndarray,
                  obs: np.ndarray, shape: PolicyShape) -> np.ndarray:
    """Gradient of sum_j delta_out_j o_j w.r.t. theta: eq. 6 for the linear outputs, eq. 7
    for the tanh hidden units, then eq. 3 (local gradient times the unit's input)."""
    w2 = unpack(theta, shape)["w2"].tolist()
    d_out = np.asarray(delta_out, dtype=float).tolist()
    delta_hidden = []
    for h, act in enumerate(np.asarray(hidden, dtype=float).tolist()):
        back = 0.0  # W2^T delta, summed over the outputs in order
        for a, d in enumerate(d_out):
            back += w2[a][h] * d
        delta_hidden.append((1.0 - act * act) * back)
    delta_hidden = np.array(delta_hidden)
    return pack({"w1": np.outer(delta_hidden, obs), "b1": delta_hidden,
                 "w2": np.outer(delta_out, hidden), "b2": delta_out}, shape)


def _log_probs(probs) -> list[float]:
    return [pm.log(max(float(p), 1e-300)) for p in probs]


def entropy(probs: np.ndarray) -> float:
    total = 0.0
    for p, log_p in zip(probs, _log_probs(probs), strict=True):
        total -= float(p) * log_p
    return total


def grad_entropy(theta: np.ndarray, obs: np.ndarray, shape: PolicyShape,
                 probs: np.ndarray | None = None, hidden: np.ndarray | None = None) -> np.ndarray:
    """d H(pi(.|obs)) / d theta. With logits o, dH/do_j = -p_j (log p_j + H); the rest is the
    same backpropagation as ``grad_log_prob``."""
    if probs is None or hidden is None:
        probs, hidden = forward(theta, obs, shape)
    log_p = np.array(_log_probs(probs))
    return backpropagate(theta, -probs * (log_p + entropy(probs)), hidden, obs, shape)


@dataclass(frozen=True)
class PolicyConfig:
    shape: PolicyShape = field(default_factory=PolicyShape)
    init_scale: float = 0.1
    """Initial weights uniform in +-init_scale. docs/task.md."""
    obs_scale: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Multiplies [f_x, f_y, df_x/dt, df_y/dt] before the network (1 = the paper's raw
    features)."""
