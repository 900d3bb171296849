"""``GarbiTargetReaching-v0``: the paper's target-reaching task as a Gymnasium environment.

The observation is what the trainer's policy sees, ``[f_x, f_y, df_x/dt, df_y/dt]``
(times ``obs_scale``, the raw features by default as the paper fixes them). The four
actions are the action table's (surge, yaw) moves. Rewards, resets and the time-out are
the task's (``garbi_hil.core.task``, docs/task.md): 0 and the episode *terminates* on
success, -20 near the image edge, -1 otherwise; at the 500th step without success the
episode is *truncated*. Every reset puts the robot at the origin, heading 0, at rest, and
the target at a uniform bearing inside the field of view and a uniform distance.

Random numbers are only drawn at resets (the model is deterministic): two uniforms from
``self.np_random``, seeded by ``reset(seed=...)``. ``reset_stream="garbi-eval"`` draws them
instead from NumPy's legacy generator as ``garbi-eval`` does, where one stream carries two
uniforms per reset and one per step (the action draw): 1,000 consecutive episodes after
``reset(seed=12345)`` then start where ``garbi-eval``'s do, for any deterministic policy.
The step's draw is handed over in ``info["action_uniform"]`` (for the next action) so a
sampling policy can take ``garbi-eval``'s exact actions too. ``reset(options={"target_xy":
(x, y)})`` places the target by hand and draws nothing.

Each step is one call of a compiled function (``garbi_hil.gym.compiled``) on the training
kernel's model; ``garbi_hil.gym.reference`` is the same environment over the pure core,
and ``tests/gym/test_gym.py`` checks the two against each other step for step.
"""

from __future__ import annotations

import operator
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from garbi_hil.core import task as task_rules
from garbi_hil.core.params import GarbiParams
from garbi_hil.gym import compiled
from garbi_hil.train import fastmodel, kernel

RESET_STREAMS = ("gymnasium", "garbi-eval")


def observation_space(params: GarbiParams, obs_scale) -> spaces.Box:
    """Bounds of ``[f_x, f_y, df_x/dt, df_y/dt] * obs_scale``. f_x is clipped to [0, 1];
    a visible target has |f_y| <= 1 and a lost one keeps its last f_y (a start may be
    outside the view if the reset bearing exceeds it). A derivative is a dot product of
    the weights with values in a range, so it is bounded by the positive weights' sum
    times the range's width."""
    fy_max = max(1.0, params.task.reset_bearing_fraction)
    weights = kernel.sg_weights(params)
    gain = float(np.sum(weights[weights > 0.0]))
    high = np.array([1.0, fy_max, gain * 1.0, gain * 2.0 * fy_max])
    low = np.array([0.0, -fy_max, -high[2], -high[3]])
    scale = np.asarray(obs_scale, dtype=np.float64)
    if scale.shape != (4,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0.0):
        raise ValueError(f"obs_scale must be 4 positive numbers, got {obs_scale!r}")
    # A hair of slack: rounding in the weighted sums must not step outside the box.
    return spaces.Box(low * scale * (1 + 1e-9) - 1e-12, high * scale * (1 + 1e-9) + 1e-12,
                      dtype=np.float64)


def check_action(action, n_actions: int) -> int:
    """The action as an int in [0, n), or a clear error."""
    try:
        a = operator.index(action)
    except TypeError:
        raise ValueError(f"action must be an integer in [0, {n_actions}), got {action!r}") \
            from None
    if not 0 <= a < n_actions:
        raise ValueError(f"action {a} outside [0, {n_actions})")
    return a


class GarbiTargetReachingEnv(gym.Env):
    """The target-reaching task on the compiled model (one control step per call)."""

    metadata = {"render_modes": []}

    def __init__(self, params: GarbiParams | None = None, obs_scale=(1.0, 1.0, 1.0, 1.0),
                 reset_stream: str = "gymnasium"):
        self.params = params or GarbiParams()
        if self.params.task.feature_noise_std != 0.0:
            raise ValueError("GarbiTargetReaching-v0 models exact features "
                             "(feature_noise_std = 0)")
        if reset_stream not in RESET_STREAMS:
            raise ValueError(f"reset_stream must be one of {RESET_STREAMS}, got {reset_stream!r}")
        self.reset_stream = reset_stream
        self.obs_scale = np.asarray(obs_scale, dtype=np.float64)
        self.observation_space = observation_space(self.params, obs_scale)
        self.action_space = spaces.Discrete(self.params.actions.n_actions)
        self._const = compiled.pack_constants(self.params, self.obs_scale)
        self._k = fastmodel.constants(self.params)
        self._rewards = tuple(task_rules.reward_for(e, self.params.task) for e in range(4))
        self._max_steps = float(self.params.task.max_steps)
        self._mem = compiled.lane_memory(1, self.params)[0]
        self._obs = self._mem[compiled.M_OBS:compiled.M_OBS + 4]
        self._legacy = np.random.RandomState(0)  # replaced at the first seeded reset
        self._action_uniform = float("nan")
        self._done = True

    def _draw(self) -> float:
        return float(self._legacy.random_sample())

    def _place(self, options: dict[str, Any] | None) -> None:
        if options and "target_xy" in options:
            tx, ty = (float(v) for v in options["target_xy"])
            if not (np.isfinite(tx) and np.isfinite(ty)):
                raise ValueError(f"target_xy must be finite, got {options['target_xy']!r}")
        elif self.reset_stream == "garbi-eval":
            tx, ty = fastmodel.reset_target(self._draw(), self._draw(), self._k)
        else:
            u_bearing, u_distance = self.np_random.random(2)
            tx, ty = fastmodel.reset_target(u_bearing, u_distance, self._k)
        compiled.reset_lane(self._mem, tx, ty, self._const)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None and self.reset_stream == "garbi-eval":
            self._legacy = np.random.RandomState(seed)
        self._place(options)
        self._done = False
        info = self._info(-1)
        info["target_xy"] = self.target_xy
        return self._obs.copy(), info

    def _info(self, event: int) -> dict[str, Any]:
        info: dict[str, Any] = {"steps": int(self._mem[compiled.M_STEPS]), "event": event}
        if self.reset_stream == "garbi-eval" and not self._done:
            self._action_uniform = self._draw()
            info["action_uniform"] = self._action_uniform
        return info

    def step(self, action):
        if self._done:
            raise RuntimeError("the episode has ended: call reset() before step()")
        a = check_action(action, self.action_space.n)
        event = compiled.step_lane(self._mem, a, self._const)
        terminated = event == task_rules.EVENT_SUCCESS
        truncated = not terminated and bool(self._mem[compiled.M_STEPS] >= self._max_steps)
        self._done = terminated or truncated
        return self._obs.copy(), self._rewards[event], terminated, truncated, self._info(event)

    @property
    def target_xy(self) -> tuple[float, float]:
        """Where this episode's target is [m]."""
        m = compiled.M_TARGET
        return float(self._mem[m]), float(self._mem[m + 1])

    @property
    def vehicle_state(self) -> np.ndarray:
        """``[x, y, cos psi, sin psi, u, r, f_port, f_stbd]`` now (a copy)."""
        return self._mem[compiled.M_STATE:compiled.M_STATE + 8].copy()
