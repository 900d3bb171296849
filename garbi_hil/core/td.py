"""Value-function learners beside OLPOMDP, as pure reference functions.

The compiled loops in ``garbi_hil.train.learners`` are a second implementation of these;
``tests/train/test_learners.py`` checks them against each other step by step.

Tile coding (Sutton & Barto 2018, sec. 9.5.4): the observation y = (f_x, f_y, df_x/dt,
df_y/dt) is clipped to a box and cut by ``tilings`` grids, each ``bins[d] + 1`` tiles wide
in dimension d and shifted by ``((t (2 d + 1)) mod tilings + 1/2) / tilings`` of a tile
(the asymmetric displacements 1, 3, 5, 7). The half step keeps every grid line off the
box's centre: f_y and the derivatives sit at exactly 0 often (a held feature's derivative
is 0 up to rounding), and a line there would split such states by rounding noise. Each
grid gives one active binary feature, so a state has exactly ``tilings`` active features
out of ``n_features``.

SARSA(lambda) with replacing traces (Singh & Sutton 1996), epsilon-greedy, one weight per
(feature, action):

    delta   = r + gamma Q(y', a') - Q(y, a)     (gamma max_b Q(y', b) at the time-out,
                                                  r alone at success: it ends the episode)
    e      <- gamma lambda e, entries below ``trace_cut`` dropped; e(F(y), a) = 1
    w      <- w + (alpha / tilings) delta e

Actor-critic: the actor is OLPOMDP's update (Algorithm 1, 3.d-e) with the reward replaced
by the critic's TD error, on the same 4-3-4 network; the critic is linear TD(lambda_v) over
the tile features, with the same discount beta:

    delta   = r + beta V(y') - V(y)             (V(y') = 0 at success; bootstrap at time-out)
    e_v    <- beta lambda_v e_v (cut as above); e_v(F(y)) = 1
    w      <- w + (alpha_v / tilings) delta e_v
    z      <- beta lambda z + grad log mu_u(theta, y)
    theta  <- theta + alpha delta z

With lambda = 1 the actor's sum of updates over an episode is GPOMDP's estimate with the
state-value baseline V subtracted from each discounted return-to-go (the TD errors
telescope), so it isolates variance reduction; with V = 0 it is exactly OLPOMDP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from garbi_hil.core import policy as mlp


@dataclass(frozen=True)
class TileConfig:
    tilings: int = 8
    """Number of offset grids; each gives one active feature."""
    bins: tuple[int, int, int, int] = (10, 10, 4, 4)
    """Tiles across the box per dimension (f_x, f_y, df_x/dt, df_y/dt) and grid."""
    low: tuple[float, float, float, float] = (0.0, -1.0, -3.0, -3.0)
    """Lower corner of the box; the observation is clipped into it [1, 1, 1/s, 1/s]."""
    high: tuple[float, float, float, float] = (1.0, 1.0, 3.0, 3.0)
    """Upper corner of the box [1, 1, 1/s, 1/s]."""

    def __post_init__(self) -> None:
        if self.tilings < 1:
            raise ValueError(f"tilings must be >= 1, got {self.tilings}")
        if len(self.bins) != 4 or min(self.bins) < 1:
            raise ValueError(f"bins must be 4 positive integers, got {self.bins}")
        if not all(h > lo for lo, h in zip(self.low, self.high, strict=True)):
            raise ValueError("every high must exceed its low")

    @property
    def tiles_per_tiling(self) -> int:
        return math.prod(b + 1 for b in self.bins)

    @property
    def n_features(self) -> int:
        return self.tilings * self.tiles_per_tiling


def tile_indices(obs, tiles: TileConfig) -> np.ndarray:
    """The ``tilings`` active feature indices of observation ``obs`` (one per grid, grid t
    in block t)."""
    out = np.zeros(tiles.tilings, dtype=np.int64)
    for t in range(tiles.tilings):
        index = 0
        for d in range(4):
            span = tiles.high[d] - tiles.low[d]
            x = min(1.0, max(0.0, (float(obs[d]) - tiles.low[d]) / span)) * tiles.bins[d]
            offset = ((t * (2 * d + 1)) % tiles.tilings + 0.5) / tiles.tilings
            index = index * (tiles.bins[d] + 1) + int(math.floor(x + offset))
        out[t] = t * tiles.tiles_per_tiling + index
    return out


@dataclass(frozen=True)
class SarsaConfig:
    alpha: float = 0.3
    """Step size, divided by the number of tilings (0.3: best of 0.05, 0.1, 0.3 in
    docs/results/learners)."""
    trace_decay: float = 0.9
    """lambda of the replacing traces."""
    epsilon: float = 0.01
    """Probability of a uniformly random action (the rest greedy, ties to the lowest)."""
    trace_cut: float = 0.01
    """Trace entries below this are dropped (keeps the update sparse)."""

    def __post_init__(self) -> None:
        if not (self.alpha >= 0.0 and np.isfinite(self.alpha)):
            raise ValueError(f"alpha must be >= 0, got {self.alpha}")
        if not 0.0 <= self.trace_decay <= 1.0:
            raise ValueError(f"trace_decay must lie in [0, 1], got {self.trace_decay}")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must lie in [0, 1], got {self.epsilon}")
        if not 0.0 < self.trace_cut < 1.0:
            raise ValueError(f"trace_cut must lie in (0, 1), got {self.trace_cut}")


@dataclass(frozen=True)
class ActorCriticConfig:
    critic_alpha: float = 0.1
    """Critic step size, divided by the number of tilings."""
    critic_lambda: float = 0.9
    """lambda_v of the critic's replacing traces."""
    actor_lambda: float = 1.0
    """lambda of the actor's trace (decay beta lambda); 1 = GPOMDP with a baseline."""
    trace_cut: float = 0.01
    """Critic trace entries below this are dropped."""

    def __post_init__(self) -> None:
        if not (self.critic_alpha >= 0.0 and np.isfinite(self.critic_alpha)):
            raise ValueError(f"critic_alpha must be >= 0, got {self.critic_alpha}")
        for name in ("critic_lambda", "actor_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if not 0.0 < self.trace_cut < 1.0:
            raise ValueError(f"trace_cut must lie in (0, 1), got {self.trace_cut}")


def q_values(w: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Q(y, .) for all actions; ``w`` is shaped (n_features, n_actions) (or (n_features,)
    for V). Summed grid by grid from 0, as the compiled loops sum: greedy choices break
    ties between nearly equal values, so the order is part of the algorithm's behaviour."""
    q = np.zeros(w.shape[1:])
    for f in features:
        q = q + w[f]
    return q


def greedy(q: np.ndarray) -> int:
    """The first action of largest value."""
    return int(np.argmax(q))


def epsilon_greedy(q: np.ndarray, uniform: float, epsilon: float) -> int:
    """One uniform decides both: below epsilon it also picks the random action."""
    if uniform < epsilon:
        return min(int(uniform / epsilon * len(q)), len(q) - 1)
    return greedy(q)


def decay_traces(e: np.ndarray, factor: float, cut: float) -> None:
    """e <- factor e in place, entries that fall below ``cut`` set to zero."""
    e *= factor
    e[e < cut] = 0.0


def sarsa_update(w: np.ndarray, e: np.ndarray, features: np.ndarray, action: int,
                 target: float, config: SarsaConfig, gamma: float) -> float:
    """One SARSA(lambda) update in place toward ``target`` (r + gamma Q(y', a'), built by the
    caller from the weights before this update); returns the TD error."""
    delta = target - float(q_values(w, features)[action])
    decay_traces(e, gamma * config.trace_decay, config.trace_cut)
    e[features, action] = 1.0
    w += (config.alpha / len(features)) * delta * e
    return delta


def td_error(reward: float, value: float, next_value: float, gamma: float,
             success: bool) -> float:
    """r + gamma V(y') - V(y), with V(y') = 0 when the step ends the episode by success."""
    return reward + (0.0 if success else gamma * next_value) - value


def critic_update(w: np.ndarray, e: np.ndarray, features: np.ndarray, delta: float,
                  config: ActorCriticConfig, gamma: float) -> None:
    """Linear TD(lambda_v) with replacing traces, in place: the semi-gradient step
    w <- w + a delta e (dV/dw is the binary feature vector)."""
    decay_traces(e, gamma * config.critic_lambda, config.trace_cut)
    e[features] = 1.0
    w += (config.critic_alpha / len(features)) * delta * e


def actor_update(theta: np.ndarray, z: np.ndarray, obs: np.ndarray, action: int,
                 delta: float, alpha: float, gamma: float, config: ActorCriticConfig,
                 shape: mlp.PolicyShape) -> None:
    """z <- gamma lambda z + grad log mu_u(theta, y); theta <- theta + alpha delta z, in place
    (the gradient from the weights before the step, as Algorithm 1)."""
    grad = mlp.grad_log_prob(theta, obs, action, shape)
    z *= gamma * config.actor_lambda
    z += grad
    theta += (alpha * delta) * z
