"""The compiled runs: SARSA(lambda) over tile features, and the actor-critic on OLPOMDP's
network. The update rules are ``garbi_hil.core.td``'s, in its order.

One run is one call, seeded with NumPy's legacy generator (numba keeps one per thread), and
draws its uniforms in the kernel's order: the initial weights (actor-critic only), two per
reset and one per action. So the actor-critic with a frozen zero critic is OLPOMDP exactly
(``tests/train/test_learners.py`` checks it against the kernel bit for bit), and a frozen policy
with ``targets`` given sees the same targets as ``garbi_hil.train.fastmodel.rollouts``.

Both write per-episode returns, steps and success flags; ``progress[0]`` counts finished
episodes for a watching thread; ``log`` (rows of 12, may have 0 rows) records the first
steps: the features before the action, the action, the reward, success, time-out, and the
features after it.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from garbi_hil.train.kernel import N_HIDDEN, N_INPUTS
from garbi_hil.train.learners.compiled import (
    E_OBS,
    EVENT_SUCCESS,
    env_advance,
    env_reset_drawn,
    grad_log_policy,
    linear_value,
    max_steps_of,
    most_probable,
    policy_forward,
    sample,
    tile_indices,
    trace_apply,
    trace_clear,
    trace_decay,
    trace_replace,
)

LOG_COLUMNS = 12


@nb.njit(cache=True, nogil=True)
def _log_step(log, row, E_before, action, reward, success, timeout, E):
    if row < log.shape[0]:
        for d in range(4):
            log[row, d] = E_before[d]
            log[row, 8 + d] = E[E_OBS + d]
        log[row, 4] = action
        log[row, 5] = reward
        log[row, 6] = 1.0 if success else 0.0
        log[row, 7] = 1.0 if timeout else 0.0
    return row + 1


@nb.njit(cache=True, nogil=True)
def _epsilon_greedy(w, feats, n_act, draw, epsilon):
    if draw < epsilon:
        return min(int(draw / epsilon * n_act), n_act - 1)
    best = 0
    best_q = linear_value(w, feats, n_act, 0)
    for a in range(1, n_act):
        q = linear_value(w, feats, n_act, a)
        if q > best_q:
            best, best_q = a, q
    return best


@nb.njit(cache=True, nogil=True)
def _max_q(w, feats, n_act):
    best = linear_value(w, feats, n_act, 0)
    for a in range(1, n_act):
        best = max(best, linear_value(w, feats, n_act, a))
    return best


@nb.njit(cache=True, nogil=True)
def sarsa_run(seed, n_episodes, k, act_surge, act_yaw, sgw, low, high, bins, tilings, alpha,
              gamma, trace_decay_, epsilon, cut, w, targets, out_returns, out_steps,
              out_success, log, progress, env_size):
    """SARSA(lambda) from the weights ``w`` (n_features x actions, flat), updated in place;
    ``alpha`` = 0 freezes them (an evaluation: ``epsilon`` = 0 makes it greedy)."""
    np.random.seed(seed)  # noqa: NPY002 (numba: legacy generator only)
    n_act = act_surge.shape[0]
    E = np.zeros(env_size)
    nxt = np.zeros(8)
    before = np.zeros(4)
    feats = np.zeros(tilings, np.int64)
    feats2 = np.zeros(tilings, np.int64)
    e = np.zeros(w.shape[0])
    active = np.zeros(w.shape[0], np.int64)
    n_active = 0
    max_steps = max_steps_of(k)
    step_scale = alpha / tilings
    learn = alpha > 0.0
    row = 0
    for episode in range(n_episodes):
        env_reset_drawn(E, episode, targets, k, sgw)
        n_active = trace_clear(e, active, n_active)
        tile_indices(E, low, high, bins, feats)
        action = _epsilon_greedy(w, feats, n_act, np.random.random(), epsilon)  # noqa: NPY002
        total = 0.0
        steps = 0
        success = False
        while True:
            for d in range(4):
                before[d] = E[E_OBS + d]
            reward, event = env_advance(E, nxt, action, k, act_surge, act_yaw, sgw)
            steps += 1
            total += reward
            success = event == EVENT_SUCCESS
            timeout = (not success) and steps >= max_steps
            next_action = 0
            if learn:
                q_sa = linear_value(w, feats, n_act, action)
            if success:
                target = reward
            else:
                tile_indices(E, low, high, bins, feats2)
                if timeout:
                    target = reward + gamma * _max_q(w, feats2, n_act) if learn else 0.0
                else:
                    next_action = _epsilon_greedy(w, feats2, n_act,
                                                  np.random.random(), epsilon)  # noqa: NPY002
                    target = (reward + gamma * linear_value(w, feats2, n_act, next_action)
                              if learn else 0.0)
            if learn:
                n_active = trace_decay(e, active, n_active, gamma * trace_decay_, cut)
                for t in range(tilings):
                    n_active = trace_replace(e, active, n_active, feats[t] * n_act + action)
                trace_apply(w, e, active, n_active, step_scale * (target - q_sa))
            row = _log_step(log, row, before, action, reward, success, timeout, E)
            if success or timeout:
                break
            feats, feats2 = feats2, feats
            action = next_action
        out_returns[episode] = total
        out_steps[episode] = steps
        out_success[episode] = success
        progress[0] += 1


@nb.njit(cache=True, nogil=True)
def actor_critic_run(seed, n_episodes, k, act_surge, act_yaw, sgw, obs_scale, low, high,
                     bins, tilings, alpha, gamma, actor_lambda, critic_alpha, critic_lambda,
                     cut, reset_trace, init_scale, keep_theta, greedy, theta, w, targets,
                     out_returns, out_steps, out_success, log, progress, env_size):
    """The actor-critic from ``theta`` (drawn uniform in +-``init_scale`` unless
    ``keep_theta``) and critic weights ``w``, both updated in place. ``alpha`` = 0 freezes
    both (an evaluation, sampling or with ``greedy`` the most probable action)."""
    np.random.seed(seed)  # noqa: NPY002 (numba: legacy generator only)
    n_act = act_surge.shape[0]
    n_par = theta.shape[0]
    if not keep_theta:
        for i in range(n_par):
            theta[i] = (2.0 * np.random.random() - 1.0) * init_scale  # noqa: NPY002
    z = np.zeros(n_par)
    grad = np.zeros(n_par)
    E = np.zeros(env_size)
    nxt = np.zeros(8)
    before = np.zeros(4)
    obs = np.zeros(N_INPUTS)
    hidden = np.zeros(N_HIDDEN)
    probs = np.zeros(n_act)
    feats = np.zeros(tilings, np.int64)
    feats2 = np.zeros(tilings, np.int64)
    e = np.zeros(w.shape[0])
    active = np.zeros(w.shape[0], np.int64)
    n_active = 0
    max_steps = max_steps_of(k)
    learn = alpha > 0.0
    critic_step = critic_alpha / tilings
    actor_decay = gamma * actor_lambda
    row = 0
    for episode in range(n_episodes):
        env_reset_drawn(E, episode, targets, k, sgw)
        if reset_trace:
            z[:] = 0.0
        n_active = trace_clear(e, active, n_active)
        tile_indices(E, low, high, bins, feats)
        value = linear_value(w, feats, 1, 0)
        total = 0.0
        steps = 0
        success = False
        while True:
            for d in range(4):
                before[d] = E[E_OBS + d]
                obs[d] = E[E_OBS + d] * obs_scale[d]
            policy_forward(theta, obs, hidden, probs)
            draw = np.random.random()  # noqa: NPY002
            action = most_probable(probs) if greedy else sample(probs, draw)
            reward, event = env_advance(E, nxt, action, k, act_surge, act_yaw, sgw)
            steps += 1
            total += reward
            success = event == EVENT_SUCCESS
            timeout = (not success) and steps >= max_steps
            if learn:
                tile_indices(E, low, high, bins, feats2)
                next_value = 0.0 if success else gamma * linear_value(w, feats2, 1, 0)
                delta = reward + next_value - value
                if critic_step > 0.0:
                    n_active = trace_decay(e, active, n_active, gamma * critic_lambda, cut)
                    for t in range(tilings):
                        n_active = trace_replace(e, active, n_active, feats[t])
                    trace_apply(w, e, active, n_active, critic_step * delta)
                grad_log_policy(theta, obs, hidden, probs, action, grad)
                step_size = alpha * delta
                for i in range(n_par):
                    z[i] = actor_decay * z[i] + grad[i]
                    theta[i] += step_size * z[i]
                feats, feats2 = feats2, feats
                value = linear_value(w, feats, 1, 0)
            row = _log_step(log, row, before, action, reward, success, timeout, E)
            if success or timeout:
                break
        out_returns[episode] = total
        out_steps[episode] = steps
        out_success[episode] = success
        progress[0] += 1
