"""Online learning over the HIL link (issue #10 §6): does ``--learn`` close the transfer gap?

Part ``adapt``: from the shipped policy, for each emulator mismatch preset (and the matched
emulator as the control), lockstep dives with online OLPOMDP (``garbi-agent --learn``)
beside the same dives without learning: same seeds, same targets (episode k goes to target
k through ``--resets``), same action-sampling stream. Part ``scratch``: a fresh policy,
initialised exactly as ``garbi-train``'s faithful run with the same seed would be, learning
over the link, beside the fast trainer's curve (see ``studies.adapt.report``).

Every dive is one emulator + agent pair started by ``garbi_hil.transfer.hil.run_hil``; its
episodes are read back from the agent's MCAP log with the contract's one episodes function
and kept as ``episodes.csv`` + ``dive.json`` in its folder (the MCAP is deleted unless
``--keep-logs``). A dive whose ``dive.json`` exists is not run again, so the command is
resumable and can run one setting at a time:

    nice -n 10 .venv/bin/python -m studies.adapt.run --part adapt --presets latency-100ms \
        --seeds 0 1 2 --episodes 300 --alphas 1e-4 1e-3 --jobs 2 --out runs/adapt
    .venv/bin/python -m studies.adapt.run --report-only --out runs/adapt \
        --results docs/results/adapt --json docs/results/adapt/summary.json
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from garbi_hil.core.params import GarbiParams
from garbi_hil.policy_file import load_policy, save_policy, shipped_policy_path
from garbi_hil.transfer.hil import HilSetting, run_hil
from studies.adapt import report, sim
from studies.adapt.dives import EPISODE_FIELDS, MATCHED, PRESETS, Dive, scratch_policy, targets_of


def run_dive(dive: Dive, out: Path, *, time_limit_s: float, keep_log: bool = False,
             policy_path: Path | None = None, say=print,
             cancel: threading.Event | None = None) -> dict:
    """One dive (or its stored record if it ran before); returns the dive record."""
    folder = dive.folder(out)
    record_path = folder / "dive.json"
    if record_path.is_file():
        record = json.loads(record_path.read_text())
        if record.get("status") in ("complete", "time limit"):
            return record
    folder.mkdir(parents=True, exist_ok=True)
    if dive.part == "scratch":
        policy_path = save_policy(folder / "initial.npz", scratch_policy(dive.seed))
    policy_path = Path(policy_path or shipped_policy_path()).resolve()
    start_policy = load_policy(policy_path)
    params = GarbiParams().replace(actions=start_policy.actions)
    plan = targets_of(dive, params)
    ckpt = folder / "final.npz"
    ckpt.unlink(missing_ok=True)
    extra: list[str] = []
    if dive.learn:
        extra += ["--learn", "--checkpoint", str(ckpt), "--checkpoint-every", "1e9"]
        if dive.alpha is not None:
            extra += ["--alpha", f"{dive.alpha:g}"]
    mismatch = None if dive.setting == MATCHED else dive.setting
    run = run_hil(policy_path, plan, HilSetting(dive.setting, mismatch), folder,
                  seed=dive.seed, greedy=False, deadline=time.monotonic() + time_limit_s,
                  keep_paths=set(), say=say, cancel=cancel, agent_extra=extra)
    with open(folder / "episodes.csv", "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(EPISODE_FIELDS)
        for e in run.episodes:
            w.writerow([e.index, f"{e.ret:g}", e.steps, int(e.success),
                        "" if e.true_success is None else int(e.true_success)])
    record = {"dive": asdict(dive), "mode": dive.mode, "status": run.status,
              "error": run.error, "wall_s": round(run.wall_s, 2), "steps": run.steps,
              "steps_per_s": run.steps_per_s, "episodes_run": len(run.episodes),
              "agent_exit": run.agent_exit, "policy": str(policy_path),
              "target_seed": dive.target_seed,
              "theta_initial": [float(v) for v in start_policy.theta]}
    if dive.learn and ckpt.is_file():
        final = load_policy(ckpt)
        record["theta_final"] = [float(v) for v in final.theta]
        record["theta_change_norm"] = float(np.linalg.norm(final.theta - start_policy.theta))
        state = final.metadata.get("checkpoint", {})
        record["learner"] = state.get("learner")
        record["steps_learned"] = state.get("steps_total")
    if not keep_log and run.log is not None:
        run.log.unlink(missing_ok=True)
    tmp = record_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    tmp.replace(record_path)
    return record


def plan_dives(args) -> list[Dive]:
    dives = []
    if args.part == "adapt":
        for setting in args.presets:
            for seed in args.seeds:
                dives.append(Dive("adapt", setting, seed, False, None, args.episodes))
                for alpha in args.alphas:
                    dives.append(Dive("adapt", setting, seed, True, alpha, args.episodes))
    else:
        for seed in args.seeds:
            dives.append(Dive("scratch", MATCHED, seed, True, None, args.episodes))
    return dives


def run_all(dives: list[Dive], out: Path, *, jobs: int, time_limit_s: float,
            keep_log: bool = False, say=print) -> list[dict]:
    """The dives, ``jobs`` at a time (each pair is about one core in lockstep)."""
    cancel = threading.Event()

    def one(dive: Dive) -> dict:
        t0 = time.monotonic()
        rec = run_dive(dive, out, time_limit_s=time_limit_s, keep_log=keep_log,
                       say=lambda s: None, cancel=cancel)
        rate = rec.get("steps_per_s") or 0.0
        say(f"{dive.part}/{dive.setting}/seed{dive.seed}/{dive.mode}: {rec['status']}, "
            f"{rec['episodes_run']} episodes, {rate:.0f} steps/s, "
            f"{time.monotonic() - t0:.0f} s" + (f": {rec['error']}" if rec["error"] else ""))
        return rec

    if jobs == 1:
        return [one(d) for d in dives]
    pool = ThreadPoolExecutor(max_workers=jobs)
    futures = [pool.submit(one, d) for d in dives]
    try:
        return [f.result() for f in futures]
    except BaseException:
        cancel.set()  # the running dives stop their processes; the queued ones never start
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _alpha(text: str) -> float | None:
    return None if text in ("policy", "default") else float(text)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", choices=("adapt", "scratch", "sim", "bound"), default="adapt",
                   help="adapt: HIL from the shipped policy; scratch: HIL from fresh weights; "
                        "sim: the adaptation in the fast simulator; bound: the planner's "
                        "bound per model mismatch on the first adapt targets "
                        "(studies/adapt/sim.py)")
    p.add_argument("--sim-runs", type=int, default=20, help="part sim: kernel runs")
    p.add_argument("--presets", nargs="+", default=[MATCHED, *PRESETS],
                   help=f"settings of part adapt: '{MATCHED}' and/or emulator presets")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=300,
                   help="episodes per dive (part scratch: the most; --time-limit cuts it)")
    p.add_argument("--alphas", nargs="+", type=_alpha, default=[None],
                   help="learning dives' --alpha values; 'policy' = as trained (1e-4)")
    p.add_argument("--jobs", type=int, default=2, help="dive pairs at once")
    p.add_argument("--time-limit", type=float, default=900.0, metavar="S",
                   help="wall-time bound of each dive")
    p.add_argument("--keep-logs", action="store_true", help="keep the dives' MCAP logs")
    p.add_argument("--out", type=Path, default=Path("runs/adapt"),
                   help="the dive folders (default: runs/adapt, ignored by git)")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: tables and figures from the dives under --out")
    p.add_argument("--results", type=Path, default=None,
                   help="write the per-episode CSV, figures and summary here")
    p.add_argument("--last", type=int, default=100, help="K of the first/last-K table")
    p.add_argument("--json", type=Path, default=None, help="summary JSON (result_record)")
    return p


def main(argv: list[str] | None = None) -> int:
    from garbi_hil.loopback import terminate_on_sigterm

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    # SIGTERM (and SIGINT, which a shell's background job ignores) cancel the running dives
    # cleanly: their processes are stopped and what they logged is kept.
    terminate_on_sigterm()
    if not args.report_only:
        from firmware_emulator import mismatch as mismatches
        for s in args.presets:
            if s != MATCHED:
                try:
                    mismatches.load(s)
                except ValueError as exc:
                    print(f"adapt: --presets: {exc}", file=sys.stderr)
                    return 2
        if args.episodes < 1 or args.jobs < 1:
            print("adapt: --episodes and --jobs must be at least 1", file=sys.stderr)
            return 2
        if args.part == "bound":
            t0 = time.monotonic()
            result = sim.physics_bound(args.episodes)
            result["wall_s"] = round(time.monotonic() - t0, 1)
            path = args.out / "sim" / "bound.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"argv": argv, **result}) + "\n")
            print(f"adapt: planner bounds in {result['wall_s']:.0f} s: {path}")
        elif args.part == "sim":
            alpha = args.alphas[0] if args.alphas else None
            result = sim.sim_adaptation(args.sim_runs, args.episodes, alpha=alpha)
            path = args.out / "sim" / ("sim.json" if alpha is None else f"sim-a{alpha:g}.json")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"argv": argv, **result}) + "\n")
            print(f"adapt: fast-simulator adaptation in {result['wall_s']:.0f} s: {path}")
        else:
            records = run_all(plan_dives(args), args.out, jobs=args.jobs,
                              time_limit_s=args.time_limit, keep_log=args.keep_logs)
            if any(r["status"] not in ("complete", "time limit") for r in records):
                print("adapt: some dives broke (see above)", file=sys.stderr)
    if args.results is not None or args.json is not None:
        report.report(args.out, args.results, args.json, argv, last_k=args.last)
    return 0


if __name__ == "__main__":
    sys.exit(main())
