"""SB3 PPO and DQN, default hyperparameters, on GarbiTargetReaching-v0, measured here.

Each (algorithm, seed) is one process with one torch thread. It trains with SB3's defaults
(``MlpPolicy``; PPO on 8 environments as in docs/task.md's calibration note, DQN on 1, its
default) and, at the planned env-step counts, evaluates its deterministic policy with
garbi-eval's evaluation: 1,000 episodes of the stream seeded 12345
(``garbi_hil.gym.evaluate``). The policy network is copied into NumPy for that, and checked
against ``model.predict``. Evaluation time is kept out of the training wall time.

Every evaluation appends a row to ``OUT/<algo>-seed<k>.csv`` (env_steps, train_wall_s,
train_cpu_s, mean_return, success_rate, mean_steps); a finished run writes
``OUT/<algo>-seed<k>.json``, and a rerun skips runs that have one (resumable per run).
``--jobs`` runs go at once. At the end the runs are gathered into ``OUT/curves.csv`` and
``OUT/summary.json`` (``studies.peers.report`` makes the figure and the table).

Needs the ``[peers]`` extra (stable-baselines3, torch), never used by ``make test``; from
the repository root, with a Python that has it (``pip install -e '.[peers]'``):

    python -m studies.peers.run --seeds 0 1 2 3 4 \\
        --ppo-steps 229376 --dqn-steps 150000 --jobs 2 --out runs/peers
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from garbi_hil.gym import ENV_ID  # noqa: E402
from garbi_hil.gym.evaluate import (  # noqa: E402
    EVAL_EPISODES,
    EVAL_SEED,
    evaluate,
    evaluate_dense,
)
from garbi_hil.provenance import code_version, environment, machine  # noqa: E402

ALGOS = ("ppo", "dqn")
N_ENVS = {"ppo": 8, "dqn": 1}
PPO_ROLLOUT = 2048
"""SB3 PPO's default n_steps per environment; its policy only changes every
PPO_ROLLOUT x N_ENVS env-steps, so its evaluations sit on those boundaries."""
FIELDS = ("algo", "seed", "env_steps", "train_wall_s", "train_cpu_s", "eval_wall_s",
          "mean_return", "success_rate", "mean_steps")


def eval_points(algo: str, total: int, n_points: int) -> list[int]:
    """0, then about log-spaced counts up to ``total`` (doubling), on PPO's update
    boundaries for PPO."""
    points = sorted({int(round(total / 2 ** k)) for k in range(n_points - 1)} | {0})
    if algo == "ppo":
        block = PPO_ROLLOUT * N_ENVS["ppo"]
        points = sorted({0} | {max(block, block * round(p / block)) for p in points if p})
    return points


class DenseNet:
    """The deterministic action of an SB3 policy in NumPy: Linear/activation layers."""

    def __init__(self, model, algo: str):
        import torch.nn as nn
        if algo == "ppo":
            modules = [*model.policy.mlp_extractor.policy_net, model.policy.action_net]
        else:
            modules = list(model.policy.q_net.q_net)
        self.layers = []
        for m in modules:
            if isinstance(m, nn.Linear):
                self.layers.append(["linear", m.weight.detach().numpy().astype(np.float64),
                                    m.bias.detach().numpy().astype(np.float64)])
            elif isinstance(m, nn.Tanh | nn.ReLU):
                self.layers.append([type(m).__name__.lower(), None, None])
            else:
                raise TypeError(f"unexpected layer {m!r} in the {algo} policy")

    def weights(self) -> list:
        return [(w, b) for kind, w, b in self.layers if kind == "linear"]

    def __call__(self, obs, _uniform=None) -> int:
        x = obs
        for kind, w, b in self.layers:
            x = w @ x + b if kind == "linear" else (np.tanh(x) if kind == "tanh"
                                                    else np.maximum(x, 0.0))
        return int(np.argmax(x))


def check_copy(net: DenseNet, model, env) -> None:
    """The NumPy copy must pick SB3's own deterministic actions."""
    obs = np.array([env.observation_space.sample() for _ in range(200)])
    theirs, _ = model.predict(obs, deterministic=True)
    ours = np.array([net(o) for o in obs])
    if not np.array_equal(theirs, ours):
        raise SystemExit(f"NumPy copy disagrees with predict on {np.sum(theirs != ours)} of 200")


def train_one(algo: str, seed: int, total: int, n_points: int, out: Path) -> dict:
    import torch
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    torch.set_num_threads(1)
    env = make_vec_env(ENV_ID, n_envs=N_ENVS[algo], seed=seed)
    model = (PPO if algo == "ppo" else DQN)("MlpPolicy", env, seed=seed, device="cpu",
                                           verbose=0)
    points = eval_points(algo, total, n_points)
    path = out / f"{algo}-seed{seed}.csv"
    clock = {"wall": 0.0, "cpu": 0.0, "eval": 0.0, "t": time.perf_counter(),
             "c": time.process_time()}
    rows: list[dict] = []

    def record(steps: int) -> None:
        now, cpu = time.perf_counter(), time.process_time()
        clock["wall"] += now - clock["t"]
        clock["cpu"] += cpu - clock["c"]
        net = DenseNet(model, algo)
        if not rows:
            check_copy(net, model, env)
        stats = evaluate_dense(net.weights(), algo == "dqn")
        if not rows and evaluate(net, 20) != evaluate_dense(net.weights(), algo == "dqn", 20):
            raise SystemExit("the compiled evaluation disagrees with the environment's")
        done = time.perf_counter()
        clock["eval"] += done - now
        rows.append({"algo": algo, "seed": seed, "env_steps": steps,
                     "train_wall_s": round(clock["wall"], 2),
                     "train_cpu_s": round(clock["cpu"], 2),
                     "eval_wall_s": round(done - now, 2),
                     "mean_return": round(stats["mean_return"], 3),
                     "success_rate": stats["success_rate"],
                     "mean_steps": round(stats["mean_steps"], 2)})
        with path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=FIELDS)
            w.writeheader()
            w.writerows(rows)
        print(f"{algo} seed {seed}: {steps} steps, {clock['wall']:.0f} s, return "
              f"{stats['mean_return']:.1f}, success {100 * stats['success_rate']:.1f} %",
              flush=True)
        clock["t"], clock["c"] = time.perf_counter(), time.process_time()

    class Evaluations(BaseCallback):
        # PPO's policy changes only after a rollout, so it is evaluated when the next one
        # starts; DQN trains within its steps, so it is evaluated at the step count.
        def _due(self) -> None:
            while len(rows) < len(points) and self.num_timesteps >= points[len(rows)]:
                record(self.num_timesteps)

        def _on_rollout_start(self) -> None:
            if algo == "ppo":
                self._due()

        def _on_step(self) -> bool:
            if algo == "dqn":
                self._due()
            return True

    record(0)
    model.learn(total_timesteps=points[-1], callback=Evaluations())
    if len(rows) < len(points):
        record(model.num_timesteps)
    result = {"algo": algo, "seed": seed, "env_steps": model.num_timesteps,
              "n_envs": N_ENVS[algo], "hyperparameters": "stable-baselines3 defaults",
              "train_wall_s": round(clock["wall"], 2), "train_cpu_s": round(clock["cpu"], 2),
              "eval_wall_s": round(clock["eval"], 2),
              "env_steps_per_s": round(model.num_timesteps / clock["wall"], 1),
              "final": rows[-1], "code_version": code_version(), "machine": machine()}
    (out / f"{algo}-seed{seed}.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def gather(out: Path, config: dict) -> dict:
    runs, rows = [], []
    for path in sorted(out.glob("*-seed*.json")):
        runs.append(json.loads(path.read_text()))
        with path.with_suffix(".csv").open() as f:
            rows.extend(csv.DictReader(f))
    with (out / "curves.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
    return {"runs": runs, "config": config}


def library_versions() -> dict:
    from importlib import metadata
    out = environment()
    for dist in ("stable-baselines3", "torch", "gymnasium"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def _orchestrate(args, jobs, running, started) -> None:
    while jobs or running:
        while jobs and len(running) < args.jobs:
            algo, seed = jobs.pop(0)
            cmd = [sys.executable, "-m", "studies.peers.run", "--one", algo, str(seed),
                   "--out", str(args.out), "--ppo-steps", str(args.ppo_steps),
                   "--dqn-steps", str(args.dqn_steps), "--evals", str(args.evals)]
            log = (args.out / f"{algo}-seed{seed}.log").open("w")
            running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT),
                            f"{algo} seed {seed}"))
        time.sleep(2)
        for proc, name in list(running):
            if proc.poll() is not None:
                running.remove((proc, name))
                print(f"{name}: exit {proc.returncode} "
                      f"({time.perf_counter() - started:.0f} s since start)", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", nargs="+", choices=ALGOS, default=list(ALGOS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--ppo-steps", type=int, default=229376, help="env-steps per PPO run")
    p.add_argument("--dqn-steps", type=int, default=150000, help="env-steps per DQN run")
    p.add_argument("--evals", type=int, default=8, help="evaluations per run, incl. step 0")
    p.add_argument("--jobs", type=int, default=2, help="runs at once")
    p.add_argument("--out", type=Path, default=Path("runs/peers"),
                   help="the runs' folder (default: runs/peers, ignored by git)")
    p.add_argument("--one", nargs=2, metavar=("ALGO", "SEED"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    steps = {"ppo": args.ppo_steps, "dqn": args.dqn_steps}
    if args.one:
        algo, seed = args.one[0], int(args.one[1])
        train_one(algo, seed, steps[algo], args.evals, args.out)
        return 0
    jobs = [(a, s) for s in args.seeds for a in args.algos
            if not (args.out / f"{a}-seed{s}.json").exists()]
    started = time.perf_counter()
    running: list[tuple[subprocess.Popen, str]] = []
    # A stopped orchestrator must not leave its runs training on: SIGTERM ends it like ^C.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        _orchestrate(args, jobs, running, started)
    finally:
        for proc, _ in running:
            proc.terminate()
        for proc, _ in running:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    config = {"command": " ".join(["python -m studies.peers.run", *(argv or sys.argv[1:])]),
              "env_id": ENV_ID, "algos": args.algos, "seeds": args.seeds,
              "env_steps": steps, "n_envs": N_ENVS, "evals_per_run": args.evals,
              "evaluation": {"episodes": EVAL_EPISODES, "seed": EVAL_SEED,
                             "policy": "deterministic (argmax)",
                             "protocol": "garbi-eval stream via reset_stream='garbi-eval'"},
              "torch_threads": 1, "code_version": code_version(),
              "environment": library_versions(), "machine": machine()}
    summary = gather(args.out, config)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {args.out}/curves.csv and {args.out}/summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
