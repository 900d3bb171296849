"""Sensitivity of the Fig. 8 experiment to the reset bearing and to the input scaling.

The protocol is the paper's (runs x 100,000 episodes per beta, alpha = 1e-4, base seed 0,
run r seeded as in ``garbi-train``, so a chunk of runs reproduces the same runs of
``garbi-train`` bit for bit). It runs in chunks of runs, so that no single job is long on a
shared machine, and every chunk also evaluates each run's final weights on two common sets
of 1,000 resets (seed 12345, as ``garbi-eval``): the full field of view and starts outside
the -20 band. ``summarise`` collects the chunks into a CSV and a JSON file.

    python -m studies.fig8.sensitivity run --setup faithful --bearing-fraction 0.9 \\
        --beta 0.95 --runs 0 50 --out runs/sensitivity
    python -m studies.fig8.sensitivity summarise runs/sensitivity \\
        --out docs/results/sensitivity
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from garbi_hil.core.params import GarbiParams
from garbi_hil.provenance import code_version, environment
from garbi_hil.train import runner
from garbi_hil.train.variants import Variant, get_variant, with_overrides

BIN = 40
FINAL_WINDOW = 1000
EVAL_SEED = 12345
EVAL_EPISODES = 1000
OUTSIDE_BAND = 0.9
"""Reset bearing fraction that keeps |f_y| at reset below the -20 band's 0.9."""
EVAL_FRACTIONS = (1.0, OUTSIDE_BAND)


@dataclass(frozen=True)
class SetUp:
    name: str
    variant: str
    description: str
    overrides: tuple[tuple[str, object], ...] = ()

    def build(self, bearing_fraction: float) -> Variant:
        v = with_overrides(get_variant(self.variant), **dict(self.overrides))
        return replace(v, params=with_bearing(v.params, bearing_fraction))


SETUPS = {s.name: s for s in (
    SetUp("faithful", "faithful", "Algorithm 1 as published (variant faithful)"),
    SetUp("open-choices", "open-choices",
          "trace reset + inputs x(3,3,1,1) + init +-0.02 (variant open-choices)"),
    SetUp("open-choices-unscaled", "open-choices",
          "trace reset + init +-0.02, raw inputs (open-choices without the input scaling)",
          (("obs_scale", (1.0, 1.0, 1.0, 1.0)),)),
)}


def with_bearing(params: GarbiParams, fraction: float) -> GarbiParams:
    return replace(params, task=replace(params.task, reset_bearing_fraction=fraction))


def chunk_name(setup: str, fraction: float, beta: float, start: int, stop: int) -> str:
    return f"{setup}_bf{fraction:g}_b{beta:g}_r{start:03d}-{stop:03d}.npz"


def eta(returns: np.ndarray, steps: np.ndarray) -> float:
    """Average reward per step: total reward over total steps (a ratio of sums)."""
    return float(returns.astype(np.float64).sum() / steps.astype(np.int64).sum())


def evaluate_theta(theta: np.ndarray, variant: Variant, fraction: float) -> dict:
    params = with_bearing(variant.params, fraction)
    returns, steps, successes, _ = runner.one_run(EVAL_SEED, EVAL_EPISODES, params, None,
                                                  variant.policy, theta=theta)
    return {"mean_return": float(returns.astype(np.float64).mean()),
            "success_rate": float(successes.mean()), "mean_steps": float(steps.mean()),
            "eta": eta(returns, steps)}


def train_chunk(setup: SetUp, fraction: float, beta: float, start: int, stop: int,
                episodes: int, seed: int, jobs: int) -> dict[str, np.ndarray]:
    variant = setup.build(fraction)
    learner = replace(variant.learner, beta=beta)
    n = stop - start
    n_bins = episodes // BIN
    out = {
        "run": np.arange(start, stop), "seed": np.zeros(n, np.int64),
        "final_return": np.zeros(n), "final_success": np.zeros(n), "final_steps": np.zeros(n),
        "curve": np.zeros((n, n_bins), np.float32),
        "theta": np.zeros((n, variant.policy.shape.n_params)),
    }
    for f in EVAL_FRACTIONS:
        for key in ("mean_return", "success_rate", "mean_steps", "eta"):
            out[f"eval_bf{f:g}_{key}"] = np.zeros(n)

    def work(i: int) -> None:
        run_seed = runner.run_seed(seed, start + i)
        returns, steps, successes, theta = runner.one_run(run_seed, episodes, variant.params,
                                                          learner, variant.policy)
        w = min(FINAL_WINDOW, episodes)
        out["seed"][i] = run_seed
        out["final_return"][i] = returns[-w:].astype(np.float64).mean()
        out["final_success"][i] = successes[-w:].mean()
        out["final_steps"][i] = steps[-w:].mean()
        out["curve"][i] = runner.binned(returns, BIN)
        out["theta"][i] = theta
        for f in EVAL_FRACTIONS:
            for key, value in evaluate_theta(theta, variant, f).items():
                out[f"eval_bf{f:g}_{key}"][i] = value

    runner.warm_up()
    with ThreadPoolExecutor(max_workers=runner.available_jobs(jobs)) as pool:
        list(pool.map(work, range(n)))
    return out


def run_command(args) -> int:
    setup = SETUPS[args.setup]
    start, stop = args.runs
    if not 0 <= start < stop:
        raise SystemExit("--runs needs START < STOP")
    args.out.mkdir(parents=True, exist_ok=True)
    version = code_version()
    for beta in args.beta:
        t0 = time.perf_counter()
        arrays = train_chunk(setup, args.bearing_fraction, beta, start, stop, args.episodes,
                             args.seed, args.jobs)
        wall = time.perf_counter() - t0
        variant = setup.build(args.bearing_fraction)
        meta = {"command": "python -m studies.fig8.sensitivity " + " ".join(sys.argv[1:]),
                "code_version": version, "environment": environment(),
                "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "setup": setup.name, "description": setup.description,
                "bearing_fraction": args.bearing_fraction, "beta": beta,
                "runs": [start, stop], "episodes": args.episodes, "seed": args.seed,
                "jobs": runner.available_jobs(args.jobs), "wall_time_s": round(wall, 1),
                "learner": asdict(replace(variant.learner, beta=beta)),
                "policy": asdict(variant.policy), "params": variant.params.to_dict(),
                "eval": {"seed": EVAL_SEED, "episodes": EVAL_EPISODES,
                         "bearing_fractions": list(EVAL_FRACTIONS)}}
        path = args.out / chunk_name(setup.name, args.bearing_fraction, beta, start, stop)
        np.savez_compressed(path, meta=json.dumps(meta), **arrays)
        print(f"{path}: final {arrays['final_return'].mean():.1f}, "
              f"success {100 * arrays['final_success'].mean():.1f} % ({wall:.0f} s)",
              flush=True)
    return 0


def load_chunks(folder: Path) -> dict[tuple[str, float, float], dict]:
    """Chunks grouped by (set-up, bearing fraction, beta), runs in order."""
    groups: dict[tuple[str, float, float], list[tuple[dict, dict]]] = {}
    for path in sorted(folder.glob("*.npz")):
        with np.load(path) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: data[k] for k in data.files if k != "meta"}
        key = (meta["setup"], meta["bearing_fraction"], meta["beta"])
        groups.setdefault(key, []).append((meta, arrays))
    merged = {}
    for key, chunks in groups.items():
        chunks.sort(key=lambda c: c[0]["runs"][0])
        runs = np.concatenate([a["run"] for _, a in chunks])
        if not np.array_equal(runs, np.arange(len(runs))):
            raise SystemExit(f"{key}: runs {runs.min()}..{runs.max()} are not contiguous from 0")
        episodes = {m["episodes"] for m, _ in chunks}
        if len(episodes) != 1:
            raise SystemExit(f"{key}: chunks with different episode counts {episodes}")
        arrays = {k: np.concatenate([a[k] for _, a in chunks]) for k in chunks[0][1]}
        merged[key] = {"metas": [m for m, _ in chunks], "arrays": arrays}
    return merged


def group_row(key, group) -> dict:
    setup, fraction, beta = key
    a = group["arrays"]
    final = a["final_return"]
    curve = a["curve"].astype(np.float64).mean(axis=0)
    row = {
        "setup": setup, "reset_bearing_fraction": fraction, "beta": beta,
        "runs": len(final), "episodes": group["metas"][0]["episodes"],
        "final_mean": round(float(final.mean()), 1),
        "final_std": round(float(final.std(ddof=1)), 1) if len(final) > 1 else 0.0,
        "final_median": round(float(np.median(final)), 1),
        "final_success": round(float(a["final_success"].mean()), 4),
        "best_bin": round(float(curve.max()), 1),
        "episodes_to_minus_100": runner.episodes_to_reach(curve, -100.0, BIN),
        "episodes_to_minus_50": runner.episodes_to_reach(curve, -50.0, BIN),
        "runs_above_minus_50": int((final >= -50.0).sum()),
        "runs_below_minus_300": int((final < -300.0).sum()),
    }
    for f in EVAL_FRACTIONS:
        for k in ("mean_return", "success_rate", "eta"):
            row[f"eval_bf{f:g}_{k}"] = round(float(a[f"eval_bf{f:g}_{k}"].mean()), 4)
    row["wall_time_s"] = round(sum(m["wall_time_s"] for m in group["metas"]), 1)
    return row


def reference_rows(spec: str) -> list[dict]:
    """Rows of a committed garbi-train summary (``SETUP=PATH``), full field of view."""
    setup, path = spec.split("=", 1)
    summary = json.loads(Path(path).read_text())
    if summary["config"]["params"]["task"]["reset_bearing_fraction"] != 1.0:
        raise SystemExit(f"{path}: not a full field-of-view experiment")
    rows = []
    for beta, st in summary["per_beta"].items():
        rows.append({
            "setup": setup, "reset_bearing_fraction": 1.0, "beta": float(beta),
            "runs": summary["config"]["runs"], "episodes": summary["config"]["episodes"],
            "final_mean": round(st["final_mean_return"], 1),
            "final_std": round(st["final_std_across_runs"], 1),
            "final_median": round(st["final_median_return"], 1),
            "final_success": round(st["final_success_rate"], 4),
            "best_bin": round(st["best_bin_mean"], 1),
            "episodes_to_minus_100": st["episodes_to_minus_100"],
            "episodes_to_minus_50": st["episodes_to_minus_50"],
            "runs_above_minus_50": st["runs_final_above_minus_50"],
            "source": f"{path} ({summary['command']}; {summary['code_version']})"})
    return rows


def markdown(csv_path: Path) -> str:
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    lines = ["| set-up | starts | β | runs × episodes | final return (mean ± sd) | median run "
             "| success | runs ≥ −50 | runs < −300 | episodes to −100 | final weights on "
             "full-FOV resets: return, success, η | on outside-band resets: return, success, "
             "η |", "|---" * 12 + "|"]
    for r in rows:
        starts = "full FOV" if float(r["reset_bearing_fraction"]) == 1.0 else "outside band"
        ev = []
        for f in ("1", "0.9"):
            if r.get(f"eval_bf{f}_mean_return"):
                ev.append(f"{float(r[f'eval_bf{f}_mean_return']):.1f}, "
                          f"{100 * float(r[f'eval_bf{f}_success_rate']):.1f} %, "
                          f"{float(r[f'eval_bf{f}_eta']):.3f}")
            else:
                ev.append("—")
        to100 = r["episodes_to_minus_100"]
        to100 = f"{int(to100):,}" if to100 not in ("", "None") else "not reached"
        lines.append(
            f"| {r['setup']} | {starts} | {float(r['beta']):g} | {r['runs']} × "
            f"{int(r['episodes']):,} | {float(r['final_mean']):.1f} ± {float(r['final_std']):.1f} "
            f"| {float(r['final_median']):.1f} | {100 * float(r['final_success']):.1f} % | "
            f"{r['runs_above_minus_50']} | {r.get('runs_below_minus_300') or '—'} | {to100} | "
            f"{ev[0]} | {ev[1]} |")
    return "\n".join(lines) + "\n"


def summarise_command(args) -> int:
    groups = load_chunks(args.folder)
    if not groups:
        raise SystemExit(f"no chunks in {args.folder}")
    order = list(SETUPS)
    keys = sorted(groups, key=lambda k: (order.index(k[0]), -k[1], k[2]))
    rows = [group_row(k, groups[k]) for k in keys]
    for spec in args.reference:
        rows += reference_rows(spec)
    rows.sort(key=lambda r: (order.index(r["setup"]), -r["reset_bearing_fraction"], r["beta"]))
    keys_seen: list[str] = []
    for row in rows:
        keys_seen += [k for k in row if k not in keys_seen]
    rows = [{k: row.get(k) for k in keys_seen} for row in rows]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.with_suffix(".csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=keys_seen)
        writer.writeheader()
        writer.writerows(rows)
    argv = sys.argv[1:]
    meta = {"command": "python -m studies.fig8.sensitivity " + " ".join(argv),
            "code_version": code_version(), "environment": environment(),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "definitions": {
                "final": f"mean over runs of each run's last {FINAL_WINDOW} training episodes",
                "eval_bf*": f"each run's final weights evaluated on {EVAL_EPISODES} resets "
                            f"(seed {EVAL_SEED}, stochastic actions) with that reset bearing "
                            "fraction, averaged over runs; eta = total reward / total steps",
                "reset_bearing_fraction": "target bearing at reset uniform in +-(fraction x "
                                          "half FOV); 0.9 keeps every start outside the -20 "
                                          "band"},
            "setups": {s.name: s.description for s in SETUPS.values()},
            "chunks": [{k: m[k] for k in ("command", "code_version", "created_utc", "setup",
                                          "bearing_fraction", "beta", "runs", "episodes",
                                          "seed", "jobs", "wall_time_s")}
                       for k in keys for m in groups[k]["metas"]],
            "configs": {f"{k[0]} bf={k[1]:g} beta={k[2]:g}": {
                x: groups[k]["metas"][0][x] for x in ("learner", "policy", "params")}
                for k in keys},
            "references": args.reference, "rows": rows}
    args.out.with_suffix(".json").write_text(json.dumps(meta, indent=2) + "\n")
    table = markdown(args.out.with_suffix(".csv"))
    args.out.with_suffix(".md").write_text(table)
    print(table, end="")
    print(f"wrote {args.out.with_suffix('.csv')} and {args.out.with_suffix('.json')}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train one chunk of runs for each beta")
    run.add_argument("--setup", choices=sorted(SETUPS), required=True)
    run.add_argument("--bearing-fraction", type=float, default=1.0,
                     help="TaskParams.reset_bearing_fraction during training [1 = full FOV]")
    run.add_argument("--beta", type=float, nargs="+", default=[0.95, 0.96, 0.97])
    run.add_argument("--runs", type=int, nargs=2, metavar=("START", "STOP"),
                     default=(0, 100), help="run indices [START, STOP) [0 100]")
    run.add_argument("--episodes", type=int, default=100_000)
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--jobs", type=int, default=1)
    run.add_argument("--out", type=Path, default=Path("runs/sensitivity"))
    summ = sub.add_parser("summarise", help="collect chunks into CSV + JSON")
    summ.add_argument("folder", type=Path)
    summ.add_argument("--out", type=Path, default=Path("docs/results/sensitivity"))
    summ.add_argument("--reference", action="append", default=[], metavar="SETUP=SUMMARY",
                      help="also list a committed full-FOV garbi-train summary.json")
    args = ap.parse_args(argv)
    return run_command(args) if args.command == "run" else summarise_command(args)


if __name__ == "__main__":
    raise SystemExit(main())

