"""The one measurement protocol for comparing policies (issue 19 §1).

Every contender runs to the same targets, and differences are taken target by target:

* two sets of 1,000 targets from the reset distribution: the planner's (seed 12345, the
  targets of ``docs/results/optimum.csv``) and a held-out set (seed 424242) that no policy
  or choice in this repository was tuned on;
* each set split into *band starts* (the first frame already has |f_y| > 0.9, inside the
  −20 band, a cost no policy can avoid) and the others, because the two carry very
  different gaps to the optimum;
* greedy returns (the most probable action; one deterministic rollout per target) and
  sampled returns (the softmax policy as trained; the mean of ``repeats`` seeded action
  streams per target) reported separately, never mixed;
* paired differences against a baseline, with t and bootstrap intervals over targets;
* a learner with several seeds is summarised by median, IQR and a bootstrap interval of
  its mean over seeds (``stats.seed_summary``).

    python -m studies.protocol.run --shipped --hand-rule --objective docs/results/objective.json \\
        --baseline shipped --out docs/results/protocol
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from garbi_hil import stats
from garbi_hil.cli_common import OneLineParser, fail
from garbi_hil.core.camera import view_target
from garbi_hil.core.params import GarbiParams
from garbi_hil.core.vehicle import VehicleState
from garbi_hil.policy_file import PolicyFileError, load_policy, shipped_policy_path
from garbi_hil.provenance import write_result
from garbi_hil.train import fastmodel
from garbi_hil.train.evaluate import params_for
from garbi_hil.train.variants import get_variant
from studies.optimum.gap import ACTION_SEED, hand_rule_returns

TARGETS_PER_SET = 1000
TARGET_SETS = {"planner": 12345, "held-out": 424242}
"""Target-set name -> seed of ``fastmodel.common_targets``. The planner's set is the one
``docs/results/optimum.csv`` solved; the held-out seed was chosen once, before any result."""
SAMPLED_REPEATS = 10
MODES = ("greedy", "sampled")


@dataclass(frozen=True)
class TargetSet:
    name: str
    seed: int
    targets: np.ndarray
    """(n, 2) target positions [m] in the robot's start frame."""
    band: np.ndarray
    """(n,) True where the first frame already puts the target inside the −20 band."""


def band_starts(targets: np.ndarray, params: GarbiParams) -> np.ndarray:
    """Whether each start's first view has |f_y| above the band's edge (the reward rule's
    ``edge_fy_abs_min``), seen from the reset pose (origin, heading 0, at rest)."""
    start = VehicleState()
    edge = params.task.edge_fy_abs_min
    return np.array([abs(view_target(start, (float(x), float(y)), params.camera,
                                     params.task).fy) > edge for x, y in targets])


def target_set(name: str, params: GarbiParams, n: int = TARGETS_PER_SET) -> TargetSet:
    seed = TARGET_SETS[name]
    targets = fastmodel.common_targets(params, seed, n)
    return TargetSet(name, seed, targets, band_starts(targets, params))


@dataclass(frozen=True)
class Contender:
    """A policy to measure: a 4-3-4 network (``theta``), or the hand rule."""

    label: str
    group: str
    params: GarbiParams
    obs_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    theta: np.ndarray | None = None
    hand_rule: bool = False


def returns_per_target(c: Contender, ts: TargetSet, mode: str,
                       repeats: int = SAMPLED_REPEATS) -> np.ndarray:
    """One return per target: greedy (one rollout) or sampled (mean of ``repeats`` action
    streams seeded ACTION_SEED, ACTION_SEED + 1, ...). The hand rule is deterministic, so
    both modes are its one rollout."""
    if c.hand_rule:
        return hand_rule_returns(c.params, ts.targets)[0]
    n = len(ts.targets)
    fm = fastmodel.MODE_GREEDY if mode == "greedy" else fastmodel.MODE_SAMPLE
    reps = 1 if mode == "greedy" else repeats
    out = np.zeros((reps, n))
    for rep in range(reps):
        rewards, offsets = fastmodel.run_rollouts(c.params, c.obs_scale, c.theta,
                                                  ACTION_SEED + rep, n, fm, targets=ts.targets)
        out[rep] = np.add.reduceat(rewards, offsets[:-1])
    return out.mean(axis=0)


def describe(values: np.ndarray, band: np.ndarray) -> dict:
    """Mean return with its t interval, on all starts, band starts and the others."""
    def part(v):
        return {"n": int(len(v)), "mean_return": stats.mean_or_none(v),
                "mean_return_ci95": stats.t_interval(v)}
    return {"all": part(values), "band": part(values[band]), "outside_band": part(values[~band])}


def contenders(shipped: bool, hand_rule: bool, policy_files: list[tuple[str, Path]],
               objective: Path | None) -> list[Contender]:
    params = GarbiParams()
    out: list[Contender] = []
    if shipped:
        policy_files = [("shipped", shipped_policy_path()), *policy_files]
    for label, path in policy_files:
        p = load_policy(path)
        out.append(Contender(label, label, params_for(p), tuple(p.obs_scale), p.theta))
    if hand_rule:
        out.append(Contender("hand rule", "hand rule", params, hand_rule=True))
    if objective is not None:
        for label, entry in json.loads(objective.read_text())["trained"].items():
            group = label.rsplit(" run ", 1)[0]
            v = get_variant(group)
            out.append(Contender(label, group, v.params, tuple(v.policy.obs_scale),
                                 np.array(entry["theta"], dtype=float)))
    return out


def measure(cs: list[Contender], sets: list[TargetSet], repeats: int) -> dict:
    """{set name: {mode: {label: per-target returns}}}."""
    return {ts.name: {mode: {c.label: returns_per_target(c, ts, mode, repeats) for c in cs}
                      for mode in MODES} for ts in sets}


def summarise(cs: list[Contender], sets: list[TargetSet], per_target: dict,
              baseline: str | None) -> dict:
    out: dict = {}
    for ts in sets:
        for mode in MODES:
            got = per_target[ts.name][mode]
            section = {"contenders": {c.label: describe(got[c.label], ts.band) for c in cs}}
            groups: dict[str, list[str]] = {}
            for c in cs:
                groups.setdefault(c.group, []).append(c.label)
            section["seed_groups"] = {
                g: stats.seed_summary([got[label].mean() for label in labels])
                for g, labels in groups.items() if len(labels) > 1}
            if baseline is not None:
                base = got[baseline]
                section["paired_against_" + baseline] = {
                    c.label: {part: stats.paired_difference(got[c.label][mask], base[mask])
                              for part, mask in (("all", slice(None)), ("band", ts.band),
                                                 ("outside_band", ~ts.band))}
                    for c in cs if c.label != baseline}
            out.setdefault(ts.name, {})[mode] = section
    return out


def write_per_target(path: Path, sets: list[TargetSet], per_target: dict,
                     labels: list[str]) -> None:
    with path.open("w", newline="") as handle:
        w = csv.writer(handle)
        w.writerow(["set", "target", "band_start", "mode", *labels])
        for ts in sets:
            for mode in MODES:
                got = per_target[ts.name][mode]
                for i in range(len(ts.targets)):
                    w.writerow([ts.name, i, int(ts.band[i]), mode,
                                *(f"{got[label][i]:g}" for label in labels)])


def _ci(ci) -> str:
    return "–" if ci is None else f"{ci[0]:.2f} to {ci[1]:.2f}"


def markdown(summary_json: Path) -> str:
    """The protocol's tables for the docs, from a summary.json it wrote."""
    record = json.loads(summary_json.read_text())
    summary, config = record["results"]["summary"], record["results"]["config"]
    lines = [f"Targets per set: {config['targets_per_set']} (band starts: "
             + ", ".join(f"{k} {v}" for k, v in config["band_starts"].items())
             + f"); sampled returns average {config['sampled_repeats']} action streams.", ""]
    lines += ["| set | mode | policy | mean return (95 % t) | band starts | other starts |",
              "|---|---|---|---|---|---|"]
    for name, per_mode in summary.items():
        for mode, section in per_mode.items():
            for label, d in section["contenders"].items():
                if " run " in label:
                    continue
                lines.append(f"| {name} | {mode} | {label} | {d['all']['mean_return']:.2f} "
                             f"({_ci(d['all']['mean_return_ci95'])}) | "
                             f"{d['band']['mean_return']:.2f} | "
                             f"{d['outside_band']['mean_return']:.2f} |")
    lines += ["", "| set | mode | learner | seeds | median | IQR | mean (95 % bootstrap) |",
              "|---|---|---|---|---|---|---|"]
    for name, per_mode in summary.items():
        for mode, section in per_mode.items():
            for g, v in section["seed_groups"].items():
                lines.append(f"| {name} | {mode} | {g} | {v['seeds']} | {v['median']:.2f} | "
                             f"{_ci(v['iqr'])} | {v['mean']:.2f} "
                             f"({_ci(v['mean_ci95_bootstrap'])}) |")
    baseline = config.get("baseline")
    if baseline:
        lines += ["", f"Paired against {baseline} (positive: better than {baseline}):", "",
                  "| set | mode | policy | mean difference (95 % bootstrap) | wins / ties / "
                  "losses | band starts | other starts |", "|---|---|---|---|---|---|---|"]
        for name, per_mode in summary.items():
            for mode, section in per_mode.items():
                for label, parts in section["paired_against_" + baseline].items():
                    a, band, out = parts["all"], parts["band"], parts["outside_band"]
                    lines.append(
                        f"| {name} | {mode} | {label} | {a['mean_difference']:+.2f} "
                        f"({_ci(a['difference_ci95_bootstrap'])}) | {a['wins']} / "
                        f"{a['ties']} / {a['losses']} | {band['mean_difference']:+.2f} | "
                        f"{out['mean_difference']:+.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(prog="studies.protocol.run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", action="append", default=[], metavar="LABEL=FILE",
                    help="a policy file to measure (repeatable)")
    ap.add_argument("--shipped", action="store_true", help="measure the shipped policy")
    ap.add_argument("--hand-rule", action="store_true", help="measure the hand rule")
    ap.add_argument("--objective", type=Path,
                    help="the trained runs stored in an objective JSON, as seed groups")
    ap.add_argument("--baseline", help="the label every other contender is paired against")
    ap.add_argument("--repeats", type=int, default=SAMPLED_REPEATS,
                    help="action streams per target for sampled returns")
    ap.add_argument("--targets", type=int, default=TARGETS_PER_SET, help="targets per set")
    ap.add_argument("--out", type=Path, help="folder for the result files")
    ap.add_argument("--markdown", type=Path, metavar="SUMMARY_JSON",
                    help="print the tables of an earlier run's summary.json and exit")
    args = ap.parse_args(argv)
    if args.markdown is not None:
        print(markdown(args.markdown), end="")
        return 0
    if args.out is None:
        ap.error("--out is required")
    files = []
    for spec in args.policy:
        label, sep, path = spec.partition("=")
        if not sep or not label:
            ap.error(f"--policy wants LABEL=FILE, got {spec!r}")
        files.append((label, Path(path)))
    try:
        cs = contenders(args.shipped, args.hand_rule, files, args.objective)
    except (PolicyFileError, OSError, KeyError, ValueError) as exc:
        return fail("studies.protocol.run", str(exc), 2)
    labels = [c.label for c in cs]
    if not cs:
        ap.error("nothing to measure: give --policy, --shipped, --hand-rule or --objective")
    if args.baseline is not None and args.baseline not in labels:
        ap.error(f"--baseline {args.baseline!r} is not among {labels}")
    if args.repeats < 1 or args.targets < 2:
        ap.error("--repeats must be >= 1 and --targets >= 2")
    params = GarbiParams()
    sets = [target_set(name, params, args.targets) for name in TARGET_SETS]
    per_target = measure(cs, sets, args.repeats)
    summary = summarise(cs, sets, per_target, args.baseline)
    args.out.mkdir(parents=True, exist_ok=True)
    write_per_target(args.out / "per_target.csv", sets, per_target, labels)
    config = {"target_sets": TARGET_SETS, "targets_per_set": args.targets,
              "band_starts": {ts.name: int(ts.band.sum()) for ts in sets},
              "sampled_repeats": args.repeats, "action_seed": ACTION_SEED,
              "bootstrap": {"resamples": stats.BOOTSTRAP_RESAMPLES,
                            "seed": stats.BOOTSTRAP_SEED}, "baseline": args.baseline}
    write_result(args.out / "summary.json", "protocol", list(argv or sys.argv[1:]),
                 {"config": config, "summary": summary}, figures=[],
                 module="studies.protocol.run")
    for ts in sets:
        for mode in MODES:
            for c in cs:
                d = summary[ts.name][mode]["contenders"][c.label]
                print(f"{ts.name:9s} {mode:8s} {c.label:28s} {d['all']['mean_return']:8.2f}"
                      f"  band {d['band']['mean_return']:8.2f}"
                      f"  outside {d['outside_band']['mean_return']:8.2f}")
    print(f"wrote {args.out / 'summary.json'} and {args.out / 'per_target.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
