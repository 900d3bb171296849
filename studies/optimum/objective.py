"""What each candidate objective says about a set of policies, on garbi-eval's 1,000 resets.

For every policy: mean return, success rate, mean steps, steps in the -20 band, the
average reward per step eta (total reward / total steps, the episodes concatenated as the
online learner sees them), and for each beta two discounted criteria:

* ``J_episode``: the episodic discounted return from the start state,
  E[sum_t beta^t r_{t+1}], the episode ending at success or time-out;
* ``V_stream``: the discounted value along the continuing stream, the mean over every step
  t of the 1,000 episodes of sum_k beta^k r_{t+k+1}, where the sum runs on into the
  following episodes (the stream is continued past the last evaluation episode). In the
  stationary limit it equals eta / (1 - beta), which is printed beside it.

Policies: uniform random; each fixed action ("always circling"); docs/task.md's hand rule;
the shipped policy; and the final weights of seeded training runs of the faithful,
open-choices and entropy variants (runs 0..N-1 of ``garbi-train --seed 0``, so they are
the first N runs of the Fig. 8 experiment).

    python -m studies.optimum.objective --out docs/results/objective
    python -m studies.optimum.objective --markdown docs/results/objective.csv
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from garbi_hil.core import sim
from garbi_hil.core.params import GarbiParams
from garbi_hil.policy_file import load_policy, shipped_policy_path
from garbi_hil.provenance import code_version, environment
from garbi_hil.train import fastmodel, runner
from garbi_hil.train.evaluate import hand_rule_action, params_for
from garbi_hil.train.variants import get_variant

BETAS = (0.95, 0.96, 0.97)
EVAL_SEED = 12345
EVAL_EPISODES = 1000
TAIL_TOLERANCE = 1e-12
"""The continuation past the last episode must be long enough that beta^length is below
this, so that truncating the stream does not change V_stream."""
TRAINED_VARIANTS = ("faithful", "open-choices", "entropy")


@dataclass(frozen=True)
class Stream:
    """Rewards of consecutive episodes: episode e is rewards[offsets[e]:offsets[e + 1]]."""

    rewards: np.ndarray
    offsets: np.ndarray

    @property
    def episodes(self) -> int:
        return len(self.offsets) - 1


def tail_steps(beta: float) -> int:
    return int(math.ceil(math.log(TAIL_TOLERANCE) / math.log(beta)))


def kernel_stream(params: GarbiParams, obs_scale, theta, mode: int, fixed_action: int,
                  seed: int, episodes: int, extra: int) -> Stream:
    """Rollouts in the compiled model (the kernel's evaluation, rewards recorded)."""
    rewards, offsets = fastmodel.run_rollouts(params, obs_scale, theta, seed,
                                              episodes + extra, mode, fixed_action)
    return Stream(rewards, offsets)


def core_stream(params: GarbiParams, action_fn, seed: int, episodes: int) -> Stream:
    """Rollouts of ``action_fn(observation)`` in the reference core, one draw per step as
    ``garbi_hil.train.evaluate.evaluate_hand_rule`` makes them."""
    source = sim.LegacyUniforms(seed)
    rewards: list[float] = []
    offsets = [0]
    for _ in range(episodes):
        state, done = sim.start_episode(source, params), False
        while not done:
            source.uniform()
            state, reward, done, _ = sim.advance(state, action_fn(state.observation), source,
                                                 params)
            rewards.append(reward)
        offsets.append(len(rewards))
    return Stream(np.array(rewards), np.array(offsets, dtype=np.int64))


def discounted_to_go(rewards: np.ndarray, beta: float) -> np.ndarray:
    """V[t] = sum_k beta^k rewards[t + k] (the stream's end truncates the sum)."""
    return lfilter([1.0], [1.0, -beta], rewards[::-1])[::-1]


def episodic_discounted(stream: Stream, n: int, beta: float) -> np.ndarray:
    """sum_t beta^t r_{t+1} of each of the first ``n`` episodes."""
    out = np.zeros(n)
    for e in range(n):
        r = stream.rewards[stream.offsets[e]:stream.offsets[e + 1]]
        out[e] = float(np.dot(beta ** np.arange(len(r)), r))
    return out


def measure(stream: Stream, n: int, params: GarbiParams, betas=BETAS) -> dict:
    """Every criterion over the first ``n`` episodes of ``stream`` (later episodes only
    continue the stream for V_stream)."""
    end = int(stream.offsets[n])
    if len(stream.rewards) - end < max(tail_steps(b) for b in betas):
        raise ValueError("the stream's continuation is too short for V_stream")
    rewards = stream.rewards[:end]
    lengths = np.diff(stream.offsets[: n + 1])
    returns = np.add.reduceat(rewards, stream.offsets[:n]) if n else np.zeros(0)
    last = rewards[stream.offsets[1:n + 1] - 1]
    success = last == params.task.reward_success
    eta = float(rewards.sum() / end)
    row = {
        "episodes": n,
        "mean_return": float(returns.mean()),
        "success_rate": float(success.mean()),
        "mean_steps": float(lengths.mean()),
        "edge_steps_per_episode": float((rewards == params.task.reward_edge).sum() / n),
        "eta": eta,
    }
    for beta in betas:
        row[f"J_episode_{beta:g}"] = float(episodic_discounted(stream, n, beta).mean())
        row[f"V_stream_{beta:g}"] = float(discounted_to_go(stream.rewards, beta)[:end].mean())
        row[f"eta_over_1_minus_beta_{beta:g}"] = eta / (1.0 - beta)
    return row


def extra_episodes(mean_steps_guess: float) -> int:
    return max(20, int(math.ceil(2.0 * tail_steps(max(BETAS)) / max(mean_steps_guess, 1.0))))


def measured_kernel(params, obs_scale, theta, mode=fastmodel.MODE_SAMPLE, fixed_action=0,
                    seed=EVAL_SEED, episodes=EVAL_EPISODES) -> dict:
    extra = 20
    while True:
        stream = kernel_stream(params, obs_scale, theta, mode, fixed_action, seed, episodes,
                               extra)
        try:
            return measure(stream, episodes, params)
        except ValueError:
            extra *= 4


def trained_policies(runs: int, episodes: int, beta: float, jobs: int) -> list[dict]:
    """Runs 0..runs-1 of each trained variant (trained with the task's default resets)."""
    out = []
    if runs == 0:
        return out
    for name in TRAINED_VARIANTS:
        v = get_variant(name)
        t0 = time.perf_counter()
        exp = runner.run_experiment([beta], runs, episodes, 0, v.params, v.learner, v.policy,
                                    jobs=jobs)
        wall = time.perf_counter() - t0
        w = min(1000, episodes)
        for r in range(runs):
            out.append({"group": name, "run": r, "seed": exp.seeds[r], "variant": v,
                        "theta": exp.thetas[0, r].copy(),
                        "final_training_return": float(
                            exp.returns[0, r, -w:].astype(np.float64).mean()),
                        "training_wall_time_s": wall})
    return out


def with_bearing(params: GarbiParams, fraction: float) -> GarbiParams:
    return params.replace(task=replace(params.task, reset_bearing_fraction=fraction))


def stored_policies(path: Path) -> list[dict]:
    """The trained runs stored in an earlier objective JSON (weights, seeds, training
    returns), instead of training them again."""
    data = json.loads(path.read_text())
    finals = {r["policy"]: r.get("final_training_return") for r in data["rows"]}
    out = []
    for label, entry in data["trained"].items():
        group, run = label.rsplit(" run ", 1)
        out.append({"group": group, "run": int(run), "seed": entry["seed"],
                    "variant": get_variant(group), "theta": np.array(entry["theta"]),
                    "final_training_return": finals.get(label),
                    "training_wall_time_s": None})
    return out


def all_rows(runs: int, episodes: int, beta: float, jobs: int,
             bearing_fraction: float = 1.0,
             trained_from: Path | None = None) -> tuple[list[dict], dict]:
    """Every policy, evaluated on resets with ``bearing_fraction`` (training always uses the
    variants' own, full field-of-view resets)."""
    params = with_bearing(GarbiParams(), bearing_fraction)
    scale1 = (1.0, 1.0, 1.0, 1.0)
    rows = []
    rows.append({"policy": "uniform random", "group": "uniform random",
                 **measured_kernel(params, scale1, None)})
    for a in range(params.actions.n_actions):
        surge, yaw = params.actions.command(a)
        rows.append({"policy": f"always action {a} (surge {surge:+g}, yaw {yaw:+g})",
                     "group": "always one action",
                     **measured_kernel(params, scale1, None, fastmodel.MODE_FIXED, a)})
    hand = core_stream(params, lambda obs: hand_rule_action(obs, params), EVAL_SEED,
                       EVAL_EPISODES + extra_episodes(30.0))
    rows.append({"policy": "hand rule (docs/task.md)", "group": "hand rule",
                 **measure(hand, EVAL_EPISODES, params)})
    shipped_path = shipped_policy_path()
    shipped = load_policy(shipped_path)
    rows.append({"policy": "shipped (policies/garbi_target_reaching.npz)", "group": "shipped",
                 **measured_kernel(with_bearing(params_for(shipped), bearing_fraction),
                                   shipped.obs_scale, shipped.theta)})
    trained = (stored_policies(trained_from) if trained_from
               else trained_policies(runs, episodes, beta, jobs))
    thetas = {}
    for t in trained:
        v = t["variant"]
        label = f"{t['group']} run {t['run']}"
        rows.append({"policy": label, "group": t["group"],
                     "final_training_return": t["final_training_return"],
                     **measured_kernel(with_bearing(v.params, bearing_fraction),
                                       v.policy.obs_scale, t["theta"])})
        thetas[label] = {"seed": t["seed"], "theta": t["theta"].tolist()}
    extra = {"shipped_policy": str(shipped_path.name),
             "shipped_training": shipped.metadata.get("training"),
             "trained": thetas,
             "trained_from": str(trained_from) if trained_from else None,
             "training_wall_time_s": {n: next((t["training_wall_time_s"] for t in trained
                                               if t["group"] == n), None)
                                      for n in TRAINED_VARIANTS}}
    return rows, extra


NUMERIC = ("mean_return", "success_rate", "mean_steps", "edge_steps_per_episode", "eta",
           *(f"{c}_{b:g}" for b in BETAS
             for c in ("J_episode", "V_stream", "eta_over_1_minus_beta")))


def group_means(rows: list[dict]) -> list[dict]:
    """One row per trained group: the mean over its runs, with the range of eta."""
    out = []
    for name in TRAINED_VARIANTS:
        members = [r for r in rows if r["group"] == name and r["policy"] != name]
        if not members:
            continue
        row = {"policy": f"{name} ({len(members)} runs, mean)", "group": name,
               "episodes": members[0]["episodes"]}
        for key in ("final_training_return", *NUMERIC):
            row[key] = float(np.mean([m[key] for m in members]))
        row["eta_min"] = min(m["eta"] for m in members)
        row["eta_max"] = max(m["eta"] for m in members)
        out.append(row)
    return out


def write_csv(path: Path, rows: list[dict], digits: int = 6) -> None:
    """Rows with different keys in one CSV (the union of keys, in first-seen order)."""
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=keys)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (round(v, digits) if isinstance(v, float) else v)
                             for k, v in row.items()})


def markdown(csv_path: Path, beta: float = 0.95) -> str:
    """The docs table, read back from the CSV: the fixed policies and the group means."""
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    shown = [r for r in rows if r["group"] not in TRAINED_VARIANTS or "runs, mean" in
             r["policy"]]
    b = f"{beta:g}"
    j_heads = " | ".join(f"J_episode β = {x:g}" for x in BETAS)
    lines = [
        f"| policy | mean return | success | mean steps | -20 steps per episode | η (per step) "
        f"| {j_heads} | V_stream β = {b} | η / (1 − β), β = {b} |",
        "|---" * (8 + len(BETAS)) + "|"]
    for r in shown:
        eta = f"{float(r['eta']):.3f}"
        if r.get("eta_min"):
            eta += f" ({float(r['eta_min']):.3f} to {float(r['eta_max']):.3f})"
        j_cells = " | ".join(f"{float(r[f'J_episode_{x:g}']):.2f}" for x in BETAS)
        lines.append(
            f"| {r['policy']} | {float(r['mean_return']):.1f} | "
            f"{100 * float(r['success_rate']):.1f} % | {float(r['mean_steps']):.1f} | "
            f"{float(r['edge_steps_per_episode']):.2f} | {eta} | {j_cells} | "
            f"{float(r[f'V_stream_{b}']):.2f} | "
            f"{float(r[f'eta_over_1_minus_beta_{b}']):.2f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=8, help="training runs per variant [8]")
    ap.add_argument("--episodes", type=int, default=100_000,
                    help="training episodes per run [100000, as Fig. 8]")
    ap.add_argument("--beta", type=float, default=0.95, help="training beta [0.95]")
    ap.add_argument("--jobs", type=int, default=1, help="training threads [1]")
    ap.add_argument("--trained-from", type=Path, metavar="JSON",
                    help="evaluate the trained runs stored in this objective JSON instead "
                         "of training them")
    ap.add_argument("--bearing-fraction", type=float, default=1.0,
                    help="reset bearing fraction of the evaluation resets [1 = full FOV; "
                         "0.9 = outside the -20 band]")
    ap.add_argument("--out", type=Path, default=Path("docs/results/objective"))
    ap.add_argument("--markdown", type=Path, metavar="CSV",
                    help="print the docs table from an existing CSV and exit")
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown(args.markdown), end="")
        return 0
    argv_list = sys.argv[1:] if argv is None else list(argv)
    version = code_version()
    t0 = time.perf_counter()
    rows, extra = all_rows(args.runs, args.episodes, args.beta, args.jobs,
                           args.bearing_fraction, args.trained_from)
    rows += group_means(rows)
    wall = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    csv_path = args.out.with_suffix(".csv")
    write_csv(csv_path, rows)
    params = with_bearing(GarbiParams(), args.bearing_fraction)
    meta = {
        "command": "python -m studies.optimum.objective " + " ".join(argv_list),
        "argv": argv_list, "code_version": version, "environment": environment(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "wall_time_s": round(wall, 1),
        "config": {"eval_seed": EVAL_SEED, "eval_episodes": EVAL_EPISODES,
                   "betas": list(BETAS), "tail_tolerance": TAIL_TOLERANCE,
                   "training": {"runs": args.runs, "episodes": args.episodes,
                                "beta": args.beta, "base_seed": 0, "jobs": args.jobs,
                                "variants": {n: {"learner": asdict(get_variant(n).learner),
                                                 "policy": asdict(get_variant(n).policy)}
                                             for n in TRAINED_VARIANTS}},
                   "params": params.to_dict()},
        "definitions": {
            "eta": "total reward / total steps over the evaluation episodes (ratio of sums)",
            "J_episode_b": "mean over episodes of sum_t b^t r_{t+1}, from the start state",
            "V_stream_b": "mean over all steps of the evaluation episodes of the discounted "
                          "sum of the rewards that follow, continuing into the next episodes",
            "edge_steps_per_episode": "steps rewarded -20 (|f_y| > 0.9), per episode"},
        **extra,
        "rows": rows,
    }
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    table = markdown(csv_path, args.beta)
    args.out.with_suffix(".md").write_text(table)
    print(table, end="")
    print(f"wrote {csv_path}, {args.out.with_suffix('.json')}, {args.out.with_suffix('.md')} "
          f"({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

