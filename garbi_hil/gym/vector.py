"""N copies of ``GarbiTargetReaching-v0`` stepped together in one compiled call.

Lane i is the single environment seeded ``seed + i`` (Gymnasium's convention for vector
seeds): the same resets, observations and rewards, which ``tests/gym/test_gym.py`` checks
against a ``SyncVectorEnv`` of single environments. Autoreset is Gymnasium's default
next-step mode: the step after a lane's episode ends resets it, ignores its action and
returns its first observation with reward 0 and neither flag set. Only the resets run
Python (two uniforms from the lane's generator).

``gymnasium.make_vec("GarbiTargetReaching-v0", num_envs=N,
vectorization_mode="vector_entry_point")`` builds one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from garbi_hil.core.params import GarbiParams
from garbi_hil.gym import compiled
from garbi_hil.gym.env import observation_space


class GarbiTargetReachingVectorEnv(VectorEnv):
    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, params: GarbiParams | None = None,
                 obs_scale=(1.0, 1.0, 1.0, 1.0)):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.params = params or GarbiParams()
        if self.params.task.feature_noise_std != 0.0:
            raise ValueError("GarbiTargetReaching-v0 models exact features "
                             "(feature_noise_std = 0)")
        self.obs_scale = np.asarray(obs_scale, dtype=np.float64)
        self.single_observation_space = observation_space(self.params, obs_scale)
        self.single_action_space = spaces.Discrete(self.params.actions.n_actions)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._const = compiled.pack_constants(self.params, self.obs_scale)
        n = self.num_envs
        self._mem = compiled.lane_memory(n, self.params)
        self._obs = np.zeros((n, 4))
        self._rngs = [seeding.np_random()[0] for _ in range(n)]
        self._pending = np.zeros(n, dtype=np.bool_)
        self._reset_xy = np.zeros((n, 2))
        self._rewards = np.zeros(n)
        self._outcome = np.zeros(n, dtype=np.int64)
        self._started = False

    def _draw_targets(self, lanes) -> None:
        """Next reset targets of ``lanes`` from their own generators."""
        if len(lanes) == 0:
            return
        uniforms = np.array([self._rngs[i].random(2) for i in lanes])
        out = np.zeros((len(lanes), 2))
        compiled.reset_targets(uniforms, self._const, out)
        self._reset_xy[lanes] = out

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None):
        super().reset(seed=seed if isinstance(seed, int) else None)
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"{len(seeds)} seeds for {n} environments")
        mask = np.ones(n, dtype=np.bool_)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=np.bool_)
            if mask.shape != (n,):
                raise ValueError(f"reset_mask must have shape ({n},), got {mask.shape}")
        if not self._started and not mask.all():
            raise ValueError("the first reset must reset every environment")
        lanes = np.flatnonzero(mask)
        for i in lanes:
            if seeds[i] is not None:
                self._rngs[i] = seeding.np_random(seeds[i])[0]
        self._draw_targets(lanes)
        m = compiled.M_OBS
        for i in lanes:
            compiled.reset_lane(self._mem[i], self._reset_xy[i, 0], self._reset_xy[i, 1],
                                self._const)
            self._obs[i] = self._mem[i, m:m + 4]
        self._draw_targets(lanes)  # each lane's next reset, drawn ahead (same sequence)
        self._pending[lanes] = False
        self._started = True
        return self._obs.copy(), {}

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        acts = np.asarray(actions)
        if acts.shape != (self.num_envs,) or acts.dtype.kind not in "iub":
            raise ValueError(f"actions must be {self.num_envs} integers, got shape "
                             f"{acts.shape} and dtype {acts.dtype}")
        n_act = self.single_action_space.n
        if acts.size and (acts.min() < 0 or acts.max() >= n_act):
            raise ValueError(f"actions outside [0, {n_act}): {acts}")
        n_reset = compiled.batch_step(acts.astype(np.int64, copy=False), self._mem, self._const,
                                      self._pending, self._reset_xy, self._obs, self._rewards,
                                      self._outcome)
        if n_reset:
            self._draw_targets(np.flatnonzero(self._outcome == compiled.WAS_RESET))
        return (self._obs.copy(), self._rewards.copy(),
                self._outcome == compiled.TERMINATED, self._outcome == compiled.TRUNCATED, {})
