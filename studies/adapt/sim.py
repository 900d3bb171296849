"""The same adaptation in the fast simulator, for the mismatches the core model can express.

``heavy`` (+30 % mass and inertia) and ``weak-thrusters`` (70 % thrust) are changes of the
vehicle parameters, so the compiled kernel can run them (``firmware_emulator.mismatch``
applies them to ``GarbiParams`` exactly as the emulator does). From the shipped policy,
with the learner settings ``garbi-agent --learn`` would use, many seeded runs learn online
for far more episodes than a HIL dive can afford; the same runs with the weights frozen
are the control. This says how many episodes online learning would need to close the
gap, and whether the HIL dives' first 500 episodes follow the simulator's.
Camera latency and camera noise act on images, which the kernel does not render.
"""

from __future__ import annotations

import numpy as np

from studies.adapt.dives import Dive, targets_of

SIM_PRESETS = ("matched", "heavy", "weak-thrusters")
BIN = 100


def _params(setting: str, policy):
    from firmware_emulator import mismatch
    from garbi_hil.train.evaluate import params_for

    params = params_for(policy)
    return params if setting == "matched" else mismatch.load(setting).apply(params)


def _learner(policy, alpha: float | None):
    from garbi_hil.agent.config import AgentConfig
    from garbi_hil.agent.startup import learner_settings

    return learner_settings(AgentConfig(learn=True, alpha=alpha), policy.metadata)


def runs_from(policy, params, learner, runs: int, episodes: int, seed: int) -> np.ndarray:
    """``runs`` kernel runs from the policy's weights; returns (runs, episodes) returns."""
    from garbi_hil.train import kernel
    from garbi_hil.train.evaluate import policy_config
    from garbi_hil.train.runner import run_seed

    config = policy_config(policy)
    k = kernel.pack_constants(params, learner, config)
    surge, yaw = kernel.action_arrays(params)
    returns = np.zeros((runs, episodes), np.float32)
    steps = np.zeros((runs, episodes), np.int16)
    successes = np.zeros((runs, episodes), np.bool_)
    thetas = np.tile(np.asarray(policy.theta, dtype=float), (runs, 1))
    seeds = np.array([run_seed(seed, r) for r in range(runs)], dtype=np.int64)
    kernel.run_batch(np.arange(runs, dtype=np.int64), seeds, episodes,
                     np.repeat(k[None, :], runs, axis=0), surge, yaw, kernel.sg_weights(params),
                     np.asarray(config.obs_scale, dtype=float), returns, steps, successes,
                     thetas, True)
    return returns.astype(float)


def sim_adaptation(runs: int = 20, episodes: int = 20_000, seed: int = 7,
                   alpha: float | None = None, hil_episodes: int = 500) -> dict:
    """Learning vs frozen, per preset, from the shipped policy; binned curves and the gap."""
    import time

    from garbi_hil.policy_file import load_policy, shipped_policy_path

    policy = load_policy(shipped_policy_path())
    learner = _learner(policy, alpha)
    t0 = time.perf_counter()
    matched_fixed = None
    out = {"runs": runs, "episodes": episodes, "seed": seed, "bin": BIN,
           "learner": {"alpha": learner.alpha, "beta": learner.beta,
                       "reset_trace_each_episode": learner.reset_trace_each_episode,
                       "entropy_weight": learner.entropy_weight},
           "settings": {}}
    for setting in SIM_PRESETS:
        params = _params(setting, policy)
        learn = runs_from(policy, params, learner, runs, episodes, seed)
        fixed = runs_from(policy, params, None, runs, episodes, seed)
        if setting == "matched":
            matched_fixed = float(fixed.mean())
        n_bins = episodes // BIN
        lb = learn[:, :n_bins * BIN].reshape(runs, n_bins, BIN).mean(2)
        fb = fixed[:, :n_bins * BIN].reshape(runs, n_bins, BIN).mean(2)
        from garbi_hil import stats
        gap = matched_fixed - float(fixed.mean())
        per_run_last = learn[:, -1000:].mean(1) - fixed[:, -1000:].mean(1)
        per_run_first = learn[:, :hil_episodes].mean(1) - fixed[:, :hil_episodes].mean(1)
        last = learn[:, -1000:].mean() - fixed[:, -1000:].mean()
        first = learn[:, :hil_episodes].mean() - fixed[:, :hil_episodes].mean()
        out["settings"][setting] = {
            "fixed_mean": float(fixed.mean()), "matched_fixed_mean": matched_fixed,
            "gap_to_matched": gap,
            "learn_minus_fixed_first": float(first),
            "learn_minus_fixed_last_1000": float(last),
            "learn_minus_fixed_first_ci95": stats.t_interval(per_run_first),
            "learn_minus_fixed_last_1000_ci95": stats.t_interval(per_run_last),
            "gap_closed_last_1000": float(last / gap) if abs(gap) > 0.05 else None,
            "bin_end": [BIN * (j + 1) for j in range(n_bins)],
            "learn_bins_mean": lb.mean(0).tolist(),
            "learn_bins_p2_5": np.percentile(lb, 2.5, 0).tolist(),
            "learn_bins_p97_5": np.percentile(lb, 97.5, 0).tolist(),
            "fixed_bins_mean": fb.mean(0).tolist(),
            "first_hil_episodes": {"learn": _ci_runs(learn[:, :hil_episodes]),
                                   "fixed": _ci_runs(fixed[:, :hil_episodes])},
        }
    out["wall_s"] = round(time.perf_counter() - t0, 2)
    return out


def _ci_runs(r: np.ndarray) -> dict:
    from garbi_hil import stats
    per_run = r.mean(1)
    return {"mean": float(per_run.mean()), "ci95_over_runs": stats.t_interval(per_run)}


def sim_figure(path, s: dict):
    import matplotlib
    import matplotlib.ticker
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(s["settings"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names), 3.5), dpi=110,
                             sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        c = s["settings"][name]
        x = np.array(c["bin_end"])
        ax.fill_between(x, c["learn_bins_p2_5"], c["learn_bins_p97_5"], color="C1",
                        alpha=0.2, lw=0)
        ax.plot(x, c["learn_bins_mean"], color="C1", lw=1.2, label="online learning")
        ax.plot(x, c["fixed_bins_mean"], color="0.35", lw=1.0, label="fixed")
        ax.axhline(c["matched_fixed_mean"], color="k", ls="--", lw=0.9,
                   label="fixed, matched model")
        ax.set_title(f"{name} (fast simulator)", fontsize=10)
        ax.set_xlabel("episode")
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(5))
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(f"return (mean of bins of {s['bin']})")
    axes[0, 0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Shipped policy learning online (α = {s['learner']['alpha']:g}) in the "
                 f"core model, {s['runs']} runs; band = 2.5–97.5 % over runs", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def physics_bound(n_targets: int = 100, node_limit: int = 200_000) -> dict:
    """The planner's bound (``studies.optimum.planner``) on the first adapt targets, for the
    matched model and each model mismatch: how much of the gap no policy could close,
    because a heavier or weaker vehicle is slower whatever it does."""
    from garbi_hil.policy_file import load_policy, shipped_policy_path
    from studies.optimum.planner import solve_target

    policy = load_policy(shipped_policy_path())
    plan = targets_of(Dive("adapt", "matched", 0, False, None, n_targets),
                      _params("matched", policy))
    out = {"targets": n_targets, "node_limit": node_limit, "target_set": "adapt seed 0",
           "settings": {}}
    for setting in SIM_PRESETS:
        params = _params(setting, policy)
        res = [solve_target(t.xy, params, node_limit) for t in plan]
        bounds = np.array([r["return_bound"] for r in res])
        shipped = np.array(_shipped_in(policy, params, plan, seed=0))
        out["settings"][setting] = {"mean_return_bound": float(bounds.mean()),
                                    "solved": int(sum(r["solved"] for r in res)),
                                    "shipped_mean_return": float(shipped.mean()),
                                    "bounds": bounds.tolist(), "shipped": shipped.tolist()}
    return out


def _shipped_in(policy, params, plan, seed: int) -> list[float]:
    """The shipped policy's returns in the core model with ``params`` (as run_fast, whose
    action streams it uses, but with the mismatched vehicle)."""
    from garbi_hil.core import sim
    from garbi_hil.core.training import evaluate_episode
    from garbi_hil.core.vehicle import VehicleState
    from garbi_hil.train.evaluate import policy_config
    from garbi_hil.transfer.fast import ACTION_SEED_OFFSET

    config = policy_config(policy)
    out = []
    for t in plan:
        source = sim.LegacyUniforms(seed + ACTION_SEED_OFFSET + t.index)
        start = sim.place(VehicleState(), t.xy, params, source)
        ret, *_ = evaluate_episode(policy.theta, start, source, params, config, False)
        out.append(float(ret))
    return out
