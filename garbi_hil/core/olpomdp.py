"""Baxter & Bartlett's OLPOMDP, as Algorithm 1 of the paper.

    z_{t+1}     = beta z_t + grad log mu_{u_t}(theta, y_t)        (Alg. 1, 3.d)
    theta_{t+1} = theta_t + alpha r(i_{t+1}) z_{t+1}               (Alg. 1, 3.e)

Options, all off by default (the published algorithm):
``reset_trace_each_episode`` sets z = 0 when an episode starts (the paper leaves this open);
``baseline_rate`` > 0 subtracts a running average of the reward from r; ``entropy_weight``
> 0 adds kappa * grad H(mu(theta, y_t)) to each update, the entropy term Williams & Peng
(1991) proposed against premature convergence of REINFORCE-type learners. The last two go
beyond the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class OlpomdpConfig:
    alpha: float = 1e-4
    """Step size. *paper*: 1e-4."""
    beta: float = 0.95
    """Trace discount in [0, 1). *paper*: 0.95 best of {0.95, 0.96, 0.97}."""
    reset_trace_each_episode: bool = False
    """Set z = 0 at every episode start. Off in the published algorithm (z_0 = 0 once)."""
    baseline_rate: float = 0.0
    """Rate of the running-average reward baseline; 0 = no baseline (the paper)."""
    entropy_weight: float = 0.0
    """kappa of the entropy term; 0 = none (the paper)."""

    def __post_init__(self) -> None:
        if not (self.alpha > 0.0 and np.isfinite(self.alpha)):
            raise ValueError(f"alpha must be a positive number, got {self.alpha}")
        if not 0.0 <= self.beta < 1.0:
            raise ValueError(f"beta must lie in [0, 1), got {self.beta}")
        if not 0.0 <= self.baseline_rate < 1.0:
            raise ValueError(f"baseline_rate must lie in [0, 1), got {self.baseline_rate}")
        if not (self.entropy_weight >= 0.0 and np.isfinite(self.entropy_weight)):
            raise ValueError(f"entropy_weight must be >= 0, got {self.entropy_weight}")


@dataclass
class OlpomdpState:
    theta: np.ndarray
    trace: np.ndarray
    baseline: float = 0.0

    @classmethod
    def start(cls, theta: np.ndarray) -> OlpomdpState:
        theta = np.array(theta, dtype=float)
        return cls(theta=theta, trace=np.zeros_like(theta))


def begin_episode(state: OlpomdpState, config: OlpomdpConfig) -> OlpomdpState:
    if config.reset_trace_each_episode:
        return OlpomdpState(state.theta, np.zeros_like(state.trace), state.baseline)
    return state


def update(state: OlpomdpState, grad_log_prob: np.ndarray, reward: float,
           config: OlpomdpConfig, grad_entropy: np.ndarray | None = None) -> OlpomdpState:
    """One step of Algorithm 1 (3.d then 3.e), returning the new learner state.
    ``grad_entropy`` is needed only when ``config.entropy_weight`` > 0."""
    trace = config.beta * state.trace + grad_log_prob
    advantage = reward - state.baseline
    theta = state.theta + config.alpha * advantage * trace
    if config.entropy_weight > 0.0:
        theta = theta + (config.alpha * config.entropy_weight) * grad_entropy
    baseline = state.baseline + config.baseline_rate * (reward - state.baseline)
    return OlpomdpState(theta=theta, trace=trace, baseline=baseline)
