"""garbi-train: the paper's experiment (Fig. 8) on the compiled kernel, on all cores.

    garbi-train --runs 100 --episodes 100000 --beta 0.95 0.96 0.97 --out runs/fig8

writes returns.npy / steps.npy (per-episode, not for git), curve.csv (bins of 40),
fig8.png, summary.json (configuration, code version, statistics) and policy.npz (the final
weights of the best run of the best beta, evaluated over 1,000 episodes).

``--learner sarsa`` or ``actor-critic`` runs a value-function learner instead, with the
same outputs (garbi_hil.train.learners.train; docs/results/learners/README.md).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from garbi_hil.cli_common import (
    EXIT_FAILURE,
    EXIT_OK,
    EXIT_USAGE,
    CommandError,
    OneLineParser,
    exit_code,
    fail,
    positive_float,
    positive_int,
    prepare_out,
    unit_interval,
)
from garbi_hil.errors import GarbiError
from garbi_hil.io.policy_file import Policy, save_policy
from garbi_hil.io.provenance import code_version, environment
from garbi_hil.train import runner
from garbi_hil.train.evaluate import evaluate_policy
from garbi_hil.train.learners.flags import LEARNERS, add_learner_flags, stray_flags
from garbi_hil.train.outputs import (
    PROG,
    argv_text,
    best_run,
    curve_rows,
    peak_rss_mib,
    write_curve_csv,
)
from garbi_hil.train.variants import DEFAULT_VARIANT, VARIANTS, get_variant, with_overrides
from garbi_hil.view.plots import learning_curves


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0],
                      epilog="Variants: " + "; ".join(f"{v.name}: {v.summary}"
                                                      for v in VARIANTS.values()))
    p.add_argument("--runs", type=positive_int, default=10,
                   help="independent runs per beta (paper: 100) [%(default)s]")
    p.add_argument("--episodes", type=positive_int, default=20_000,
                   help="episodes per run (paper: 100000) [%(default)s]")
    p.add_argument("--alpha", type=positive_float, default=None,
                   help="OLPOMDP step size (paper: 1e-4) [variant's]")
    p.add_argument("--beta", type=unit_interval, nargs="+", default=[0.95],
                   help="one or more trace discounts (paper: 0.95 0.96 0.97) [0.95]")
    p.add_argument("--variant", choices=sorted(VARIANTS), default=DEFAULT_VARIANT,
                   help="training set-up, see below [%(default)s]")
    p.add_argument("--reset-trace", action="store_true", default=None,
                   help="zero the eligibility trace at each episode start")
    p.add_argument("--no-reset-trace", dest="reset_trace", action="store_false",
                   help="never reset the trace (Algorithm 1 as published)")
    p.add_argument("--baseline-rate", type=unit_interval, default=None,
                   help="running-average reward baseline rate, 0 = none [variant's]")
    p.add_argument("--obs-scale", type=float, nargs=4, default=None,
                   metavar=("FX", "FY", "DFX", "DFY"), help="input scaling [variant's]")
    p.add_argument("--init-scale", type=positive_float, default=None,
                   help="initial weights uniform in +-this [variant's]")
    p.add_argument("--entropy", type=float, default=None, metavar="KAPPA",
                   help="entropy term weight, 0 = none (beyond the paper) [variant's]")
    p.add_argument("--learner", choices=LEARNERS, default="olpomdp",
                   help="olpomdp: Algorithm 1 (the kernel); sarsa: SARSA(lambda) over tile "
                        "features; actor-critic: OLPOMDP's update with the reward replaced by "
                        "a tile-coded TD critic's error, step size --alpha (garbi_hil.core.td) "
                        "[%(default)s]")
    add_learner_flags(p)
    p.add_argument("--seed", type=int, default=0, help="base seed of all runs [%(default)s]")
    p.add_argument("--jobs", type=int, default=0,
                   help="worker threads, 0 = all cores [%(default)s]")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the runs as Ray tasks (bit-identical to the threads): alone, a "
                        "private local Ray instance; 'auto' joins this machine's cluster; or "
                        "HOST:6379 / ray://HOST:10001 (needs the 'distributed' extra)")
    p.add_argument("--bin-size", type=positive_int, default=40,
                   help="episodes per bin of the curve (paper: 40) [%(default)s]")
    p.add_argument("--eval-episodes", type=positive_int, default=1000,
                   help="episodes to evaluate the saved policy on [%(default)s]")
    p.add_argument("--out", type=Path, default=Path("runs/train"),
                   help="output directory [%(default)s]")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return train(args)
    except GarbiError as exc:  # CommandError, or a library error (a file refused): one line
        return fail(PROG, str(exc), exit_code(exc))
    except KeyboardInterrupt:
        return fail(PROG, "interrupted; partial results were not written", EXIT_FAILURE)
    except MemoryError:
        return fail(PROG, "out of memory: lower --runs or --episodes", EXIT_FAILURE)
    except OSError as exc:
        return fail(PROG, f"could not write results: {exc}", EXIT_FAILURE)


def train(args) -> int:
    try:
        variant = with_overrides(get_variant(args.variant), alpha=args.alpha,
                                 reset_trace=args.reset_trace, baseline_rate=args.baseline_rate,
                                 obs_scale=args.obs_scale, init_scale=args.init_scale,
                                 entropy_weight=args.entropy)
    except ValueError as exc:
        raise CommandError(str(exc), EXIT_USAGE) from exc
    if args.jobs < 0:
        raise CommandError("--jobs must be 0 (all cores) or positive")
    if args.bin_size > args.episodes:
        raise CommandError("--bin-size is larger than --episodes")
    out: Path = args.out
    if args.learner != "olpomdp":
        from garbi_hil.train.learners.train import train_learner
        return train_learner(args, variant)
    if stray_flags(args):
        raise CommandError(f"{', '.join(stray_flags(args))} apply to --learner sarsa or "
                           "actor-critic only")
    prepare_out(out)
    version = code_version()  # the code that runs, not whatever is checked out at the end
    jobs = runner.available_jobs(args.jobs)
    total = len(args.beta) * args.runs * args.episodes
    where = f"Ray ({args.ray})" if args.ray else f"{jobs} threads"
    if args.ray:
        from garbi_hil.train import distributed
        try:
            distributed.connect(args.ray)
        except distributed.RayUnavailable as exc:
            raise CommandError(str(exc), EXIT_USAGE) from exc
    print(f"{PROG}: {args.runs} runs x {args.episodes} episodes x beta {args.beta} "
          f"({variant.name}) on {where} -> {out}", flush=True)
    bar = tqdm(total=total, unit="ep", unit_scale=True, disable=args.quiet, file=sys.stderr,
               smoothing=0.1)
    experiment_args = (args.beta, args.runs, args.episodes, args.seed, variant.params,
                       variant.learner, variant.policy)
    if args.ray:
        exp = distributed.run_experiment_ray(*experiment_args, address=args.ray,
                                             progress=bar.update)
    else:
        exp = runner.run_experiment(*experiment_args, jobs=jobs, progress=bar.update)
    bar.close()

    np.save(out / "returns.npy", exp.returns)
    np.save(out / "steps.npy", exp.steps)
    np.save(out / "final_thetas.npy", exp.thetas)
    rows, curves = curve_rows(exp, args.bin_size)
    write_curve_csv(out / "curve.csv", rows)
    labelled = {f"β = {b:g}": c for b, c in curves.items()}
    learning_curves(out / "fig8.png", labelled, args.bin_size,
                    f"OLPOMDP ({variant.name}), α = {variant.learner.alpha:g}, "
                    f"{args.runs} runs, mean over runs, band = 10–90 % of runs")

    per_beta = {str(b): runner.beta_summary(exp.returns[bi], exp.steps[bi],
                                            exp.successes[bi], args.bin_size)
                for bi, b in enumerate(exp.betas)}
    bi, r, final = best_run(exp)
    config = {
        "runs": args.runs, "episodes": args.episodes, "betas": list(exp.betas),
        "seed": args.seed, "jobs": jobs, "backend": where, "bin_size": args.bin_size,
        "variant": variant.name,
        "variant_summary": variant.summary, "learner": asdict(variant.learner),
        "policy": asdict(variant.policy), "params": variant.params.to_dict(),
    }
    policy = Policy(theta=exp.thetas[bi, r], shape=variant.policy.shape,
                    obs_scale=tuple(variant.policy.obs_scale), actions=variant.params.actions)
    evaluation = {"stochastic": evaluate_policy(policy, args.eval_episodes),
                  "greedy": evaluate_policy(policy, args.eval_episodes, greedy=True)}
    training_meta = {**config, "chosen_beta": exp.betas[bi], "chosen_run": r,
                     "chosen_run_seed": exp.seeds[r], "chosen_run_final_mean_return": final}
    save_policy(out / "policy.npz", policy, {"training": training_meta,
                                            "evaluation": evaluation})
    summary = {
        "command": " ".join([PROG, *(argv_text(sys.argv[1:]))]),
        "code_version": version, "environment": environment(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": config,
        "wall_time_s": round(exp.wall_time_s, 2),
        "agent_steps": exp.total_steps,
        "agent_steps_per_s": round(exp.total_steps / max(exp.wall_time_s, 1e-9)),
        "peak_rss_mib": round(peak_rss_mib(), 1),
        "per_beta": per_beta,
        "policy": {"file": "policy.npz", "beta": exp.betas[bi], "run": r,
                   "run_seed": exp.seeds[r], "final_mean_return": final,
                   "evaluation": evaluation},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for beta, s in per_beta.items():
        print(f"beta {beta}: final {s['final_mean_return']:.1f} ± "
              f"{s['final_std_across_runs']:.1f} (last {s['final_window_episodes']} episodes), "
              f"success {100 * s['final_success_rate']:.1f} %, to -100: "
              f"{s['episodes_to_minus_100']}, to -50: {s['episodes_to_minus_50']}")
    ev = evaluation["stochastic"]
    print(f"policy.npz (beta {exp.betas[bi]:g}, run {r}): success "
          f"{100 * ev['success_rate']:.1f} %, return {ev['mean_return']:.1f}, steps "
          f"{ev['mean_steps']:.1f} over {ev['episodes']} episodes")
    print(f"{exp.total_steps / 1e6:.1f} M agent-steps in {exp.wall_time_s:.1f} s; wrote "
          f"{out}/{{curve.csv,fig8.png,summary.json,policy.npz,returns.npy}}")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
