"""``garbi-train --learner sarsa|actor-critic``: the same outputs as the OLPOMDP branch.

Writes returns.npy / steps.npy, curve.csv (the same columns: beta, episode, mean, std,
p10, p90), fig8.png and summary.json (the same keys, plus the learner's configuration). The
actor-critic's final policy of the best run is a normal policy.npz, evaluated as garbi-eval
evaluates; SARSA's Q of the best run goes to q.npz (weights and the tile coder as JSON) and
its greedy policy is evaluated in the compiled loop on garbi-eval's kind of resets.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from garbi_hil.cli_common import EXIT_OK, EXIT_USAGE, CommandError, prepare_out
from garbi_hil.io.policy_file import Policy, save_policy
from garbi_hil.io.provenance import code_version, environment
from garbi_hil.train import outputs, runner
from garbi_hil.train.evaluate import evaluate_policy
from garbi_hil.train.learners.experiment import (
    Setup,
    check_setup,
    evaluate_sarsa,
    run_experiment,
)
from garbi_hil.train.learners.flags import configs
from garbi_hil.view.plots import learning_curves

TITLES = {"sarsa": "SARSA(λ), tile coding", "actor-critic": "actor-critic (TD critic)"}


def make_setup(args, variant) -> Setup:
    try:
        tiles, sarsa, ac = configs(args)
        setup = Setup(args.learner, variant.params, tiles, sarsa, ac, variant.learner,
                      variant.policy)
        check_setup(setup)
    except ValueError as exc:
        raise CommandError(str(exc), EXIT_USAGE) from exc
    if args.ray:
        raise CommandError("--ray runs the OLPOMDP kernel only; drop it for --learner "
                           f"{args.learner}", EXIT_USAGE)
    return setup


def learner_config(setup: Setup) -> dict:
    out = {"learner_kind": setup.learner, "tiles": asdict(setup.tiles)}
    if setup.learner == "sarsa":
        out["sarsa"] = asdict(setup.sarsa)
    else:
        out["actor_critic"] = asdict(setup.actor_critic)
    return out


def train_learner(args, variant) -> int:
    setup = make_setup(args, variant)
    out: Path = args.out
    prepare_out(out)
    version = code_version()
    jobs = runner.available_jobs(args.jobs)
    print(f"{outputs.PROG}: {args.learner} ({variant.name}), {args.runs} runs x {args.episodes} "
          f"episodes x beta {args.beta} on {jobs} threads -> {out}", flush=True)
    bar = tqdm(total=len(args.beta) * args.runs * args.episodes, unit="ep", unit_scale=True,
               disable=args.quiet, file=sys.stderr, smoothing=0.1)
    exp, values = run_experiment(setup, args.beta, args.runs, args.episodes, args.seed,
                                 jobs=jobs, progress=bar.update)
    bar.close()
    np.save(out / "returns.npy", exp.returns)
    np.save(out / "steps.npy", exp.steps)
    np.save(out / "final_values.npy", values)
    if setup.learner == "actor-critic":
        np.save(out / "final_thetas.npy", exp.thetas)
    rows, curves = outputs.curve_rows(exp, args.bin_size)
    outputs.write_curve_csv(out / "curve.csv", rows)
    step = (f"α = {variant.learner.alpha:g}, α_v = {setup.actor_critic.critic_alpha:g}"
            if setup.learner == "actor-critic" else
            f"α = {setup.sarsa.alpha:g}, ε = {setup.sarsa.epsilon:g}")
    learning_curves(out / "fig8.png", {f"β = {b:g}": c for b, c in curves.items()},
                    args.bin_size, f"{TITLES[setup.learner]} ({variant.name}), {step}, "
                    f"{args.runs} runs, mean over runs, band = 10–90 % of runs")
    per_beta = {str(b): runner.beta_summary(exp.returns[bi], exp.steps[bi],
                                            exp.successes[bi], args.bin_size)
                for bi, b in enumerate(exp.betas)}
    bi, r, final = outputs.best_run(exp)
    config = {"runs": args.runs, "episodes": args.episodes, "betas": list(exp.betas),
              "seed": args.seed, "jobs": jobs, "backend": f"{jobs} threads",
              "bin_size": args.bin_size, "variant": variant.name,
              "variant_summary": variant.summary, "learner": asdict(variant.learner),
              "policy": asdict(variant.policy), "params": variant.params.to_dict(),
              **learner_config(setup)}
    chosen = {"beta": exp.betas[bi], "run": r, "run_seed": exp.seeds[r],
              "final_mean_return": final}
    if setup.learner == "actor-critic":
        policy = Policy(theta=exp.thetas[bi, r], shape=variant.policy.shape,
                        obs_scale=tuple(variant.policy.obs_scale),
                        actions=variant.params.actions)
        evaluation = {"stochastic": evaluate_policy(policy, args.eval_episodes),
                      "greedy": evaluate_policy(policy, args.eval_episodes, greedy=True)}
        save_policy(out / "policy.npz", policy,
                    {"training": {**config, "chosen_beta": exp.betas[bi], "chosen_run": r,
                                  "chosen_run_seed": exp.seeds[r],
                                  "chosen_run_final_mean_return": final},
                     "evaluation": evaluation})
        saved = "policy.npz"
    else:
        beta = exp.betas[bi]
        evaluation = {"greedy": evaluate_sarsa(setup, values[bi, r], beta, args.eval_episodes),
                      "epsilon_greedy": evaluate_sarsa(setup, values[bi, r], beta,
                                                       args.eval_episodes, greedy=False)}
        np.savez(out / "q.npz", w=values[bi, r].reshape(setup.tiles.n_features, -1),
                 meta=np.array(json.dumps({"tiles": asdict(setup.tiles), **chosen,
                                           "evaluation": evaluation})))
        saved = "q.npz"
    summary = {
        "command": " ".join([outputs.PROG, *outputs.argv_text(sys.argv[1:])]),
        "code_version": version, "environment": environment(),
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": config, "wall_time_s": round(exp.wall_time_s, 2),
        "agent_steps": exp.total_steps,
        "agent_steps_per_s": round(exp.total_steps / max(exp.wall_time_s, 1e-9)),
        "peak_rss_mib": round(outputs.peak_rss_mib(), 1), "per_beta": per_beta,
        "policy": {"file": saved, **chosen, "evaluation": evaluation},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for beta, s in per_beta.items():
        print(f"beta {beta}: final {s['final_mean_return']:.1f} ± "
              f"{s['final_std_across_runs']:.1f} (last {s['final_window_episodes']} episodes), "
              f"success {100 * s['final_success_rate']:.1f} %, to -50: "
              f"{s['episodes_to_minus_50']}")
    for name, ev in evaluation.items():
        print(f"{saved} (beta {exp.betas[bi]:g}, run {r}), {name}: success "
              f"{100 * ev['success_rate']:.1f} %, return {ev['mean_return']:.1f} over "
              f"{ev['episodes']} episodes")
    print(f"{exp.total_steps / 1e6:.1f} M agent-steps in {exp.wall_time_s:.1f} s; wrote "
          f"{out}/{{curve.csv,fig8.png,summary.json,{saved},returns.npy}}")
    return EXIT_OK
