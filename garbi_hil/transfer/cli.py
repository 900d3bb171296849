"""garbi-transfer: does a policy that works in the fast simulator still work over the HIL link?

    garbi-transfer policies/garbi_target_reaching.npz --targets 200 --out runs/transfer

One seeded set of target positions, three settings: (a) the fast simulator (core model,
exact features, no images); (b) the HIL link: emulator in lockstep, rendered JPEG frames
over Zenoh, OpenCV perception and MANUAL_CONTROL over MAVLink 2 in garbi-agent; (c) the
same link with each emulator mismatch preset, and the camera presets h264 and h264-loss
(the H.264 camera of a BlueOS vehicle, in real time: docs/video.md). For each: success
rate, mean return and mean steps to the target with 95 % intervals, and the paired gap to
(a). Also a Fig. 9 plot of the deterministic targets with simulator and HIL paths overlaid.

Exit codes: 0 the gate passed; 1 the gate failed (HIL success below --threshold times the
simulator's, or below --min-success), or a HIL run broke; 2 bad arguments or policy file;
3 the HIL link never came up.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING

from garbi_hil.cli_common import (
    EXIT_FAILURE,
    EXIT_NO_LINK,
    EXIT_OK,
    CommandError,
    OneLineParser,
    fail,
    positive_float,
    positive_int,
)
from garbi_hil.loopback import terminate_on_sigterm
from garbi_hil.policy_file import PolicyFileError, load_policy, shipped_policy_path

if TYPE_CHECKING:
    from garbi_hil.transfer.hil import HilRun, HilSetting

PROG = "garbi-transfer"
DEFAULT_PRESETS = ("heavy", "weak-thrusters", "camera-noise", "latency-100ms")
"""Heavier vehicle (+30 % mass and inertia), weaker thrusters (70 %), camera noise (+12 grey
levels), 100 ms camera latency: see ``firmware_emulator.mismatch.PRESETS``."""


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0],
                      epilog=__doc__.split("\n\n", 2)[2],
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("policy", nargs="?", type=Path, default=None,
                   help="policy .npz [the shipped policies/garbi_target_reaching.npz]")
    p.add_argument("--targets", type=positive_int, default=200,
                   help="seeded target positions per setting [%(default)s]")
    p.add_argument("--seed", type=int, default=1,
                   help="seed of the target set (target i is where the emulator's sim/reset "
                        "puts seed+i), of the action sampling and of the emulator "
                        "[%(default)s]")
    p.add_argument("--presets", nargs="*", default=list(DEFAULT_PRESETS), metavar="PRESET",
                   help="emulator mismatch presets for setting (c), one HIL run each; join "
                        "presets with commas to combine them in one run; h264 and h264-loss "
                        "fly the H.264 camera in real time instead; give the flag "
                        f"alone for none [{' '.join(DEFAULT_PRESETS)}]")
    p.add_argument("--greedy", action="store_true",
                   help="take the most probable action instead of sampling, in every setting")
    p.add_argument("--threshold", type=positive_float, default=0.9,
                   help="gate: HIL success rate must reach this fraction of the simulator's "
                        "on the same targets [%(default)s]")
    p.add_argument("--min-success", type=float, default=0.5,
                   help="gate: and at least this success rate, so that a policy that fails "
                        "in both settings does not pass [%(default)s]")
    p.add_argument("--min-targets", type=positive_int, default=None, metavar="N",
                   help="gate: fail unless at least N seeded targets were judged over the "
                        "link (a run cut short by --time-limit or a broken link judges "
                        "fewer) [all of --targets]")
    p.add_argument("--no-fig9", action="store_true",
                   help="skip the 8 deterministic Fig. 9 targets (and the plot)")
    p.add_argument("--time-limit", type=positive_float, default=900.0, metavar="S",
                   help="wall-time bound of the whole test; each HIL run gets an even share "
                        "of what is left and is judged on the targets it reached "
                        "[%(default)s]")
    p.add_argument("--jobs", type=positive_int, default=1,
                   help="HIL runs at the same time (each is an emulator + agent pair, about "
                        "one core in lockstep) [%(default)s]")
    p.add_argument("--connect-timeout", type=positive_float, default=30.0, metavar="S",
                   help="seconds for the agent to reach the emulator [%(default)s]")
    p.add_argument("--out", type=Path, default=Path("runs/transfer"),
                   help="transfer.{json,csv,md}, episodes.csv, fig9_*.png and one folder of "
                        "logs per HIL run [%(default)s]")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


class _Budget:
    """Splits what is left of the time limit evenly over the HIL runs not yet started."""

    def __init__(self, deadline: float, runs: int, jobs: int):
        self.deadline, self.left, self.jobs = deadline, runs, jobs
        self.lock = threading.Lock()

    def claim(self) -> float:
        with self.lock:
            now = time.monotonic()
            share = (self.deadline - now) * min(self.jobs, self.left) / max(self.left, 1)
            self.left -= 1
            return min(self.deadline, now + max(share, 0.0))


def _setting_record(name: str, label: str, mismatch: str | None, episodes, sim_seeded,
                    status: str, run: HilRun | None) -> dict:
    from garbi_hil.transfer import stats

    rec = {"name": name, "label": label, "mismatch": mismatch, "status": status,
           "summary": stats.summarise(episodes)}
    if sim_seeded is not None:
        rec["gap"] = stats.paired_gap(episodes, sim_seeded)
    if run is not None:
        rec.update({"error": run.error, "wall_s": round(run.wall_s, 2),
                    "steps": run.steps, "steps_per_s": run.steps_per_s,
                    "agent_exit": run.agent_exit,
                    "episodes_run": len(run.episodes), "planned_episodes": run.planned,
                    "log": str(run.log)})
    return rec


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    undo = terminate_on_sigterm()
    try:
        return _main(args)
    except PolicyFileError as exc:
        return fail(PROG, str(exc), 2)
    except CommandError as exc:
        return fail(PROG, str(exc), exc.code)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; all emulator and agent processes stopped",
              file=sys.stderr)
        return 130
    finally:
        undo()


def _main(args) -> int:
    # Imported here, so that --help and usage errors stay instant.
    from firmware_emulator import mismatch as mismatches
    from garbi_hil.cli_common import prepare_out
    from garbi_hil.core.params import GarbiParams
    from garbi_hil.provenance import code_version, environment
    from garbi_hil.train.evaluate import goal_window
    from garbi_hil.transfer import report, stats
    from garbi_hil.transfer import targets as target_sets
    from garbi_hil.transfer.fast import run_fast
    from garbi_hil.transfer.hil import CAMERA_PRESETS, HilSetting, run_hil

    say = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
    started = time.monotonic()
    deadline = started + args.time_limit
    if not 0.0 <= args.min_success <= 1.0:
        raise CommandError(f"--min-success must lie in [0, 1], got {args.min_success}")
    if args.min_targets is not None and args.min_targets > args.targets:
        raise CommandError(f"--min-targets {args.min_targets} is more than --targets "
                           f"{args.targets}")
    if len(set(args.presets)) != len(args.presets):
        raise CommandError(f"--presets: each preset once, got {' '.join(args.presets)}")
    for spec in args.presets:
        if spec in CAMERA_PRESETS:
            continue
        try:
            mismatches.load(spec)
        except ValueError as exc:
            raise CommandError(f"--presets: {exc}") from exc
    policy_path = (args.policy or shipped_policy_path()).resolve()
    policy = load_policy(policy_path)
    prepare_out(args.out)
    params = GarbiParams().replace(actions=policy.actions)
    plan = target_sets.plan(args.targets, args.seed, params, with_fig9=not args.no_fig9)
    seeded = {t.index for t in plan if t.kind == "seeded"}
    fig9 = {t.index for t in plan if t.kind == "fig9"}
    settings = [HilSetting("hil")] + [HilSetting(p, camera=p) if p in CAMERA_PRESETS
                                      else HilSetting(p, p) for p in args.presets]
    say(f"{PROG}: {policy_path.name}, {args.targets} seeded targets (seed {args.seed})"
        f"{f' + {len(fig9)} Fig. 9 targets' if fig9 else ''}, "
        f"{'greedy' if args.greedy else 'sampled'} actions; settings: sim, "
        f"{', '.join(s.name for s in settings)}; time limit {args.time_limit:g} s; "
        f"out {args.out}")

    # (a) the fast simulator
    t0 = time.monotonic()
    sim_all = run_fast(policy, plan, args.seed, args.greedy)
    for e in sim_all:
        if e.index not in fig9:
            e.xy = None
    sim_seeded = [e for e in sim_all if e.index in seeded]
    sim_summary = stats.summarise(sim_seeded)
    say(f"(a) simulator: success {100 * sim_summary['success_rate']:.1f} %, mean return "
        f"{sim_summary['mean_return']:.1f} over {len(sim_seeded)} targets "
        f"({time.monotonic() - t0:.1f} s)")

    # (b) and (c) over the link
    budget = _Budget(deadline, len(settings), args.jobs)
    cancel = threading.Event()

    def one(setting: HilSetting) -> HilRun:
        label = "(b) HIL" if setting.nominal else f"(c) {setting.name}"
        extra = f", mismatch {setting.mismatch}" if setting.mismatch else ""
        clock = CAMERA_PRESETS[setting.camera] if setting.camera else "lockstep"
        say(f"{label}: emulator ({clock}{extra}) + garbi-agent on 127.0.0.1, "
            f"{len(plan)} episodes")
        run = run_hil(policy_path, plan, setting, args.out / f"hil-{setting.slug}",
                      seed=args.seed, greedy=args.greedy, deadline=budget.claim(),
                      keep_paths=fig9, say=say, connect_timeout=args.connect_timeout,
                      cancel=cancel)
        done = [e for e in run.episodes if e.index in seeded]
        ok = sum(e.success for e in done)
        rate = f"{100 * ok / len(done):.1f} %" if done else "—"
        speed = f", {run.steps_per_s:.0f} steps/s" if run.steps_per_s else ""
        say(f"{label}: {run.status}, success {rate} over {len(done)} targets "
            f"({run.wall_s:.1f} s{speed})" + (f": {run.error}" if run.error else ""))
        return run

    if args.jobs == 1:
        runs = [one(s) for s in settings]
    else:
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = [pool.submit(one, s) for s in settings]
            try:
                runs = [f.result() for f in futures]
            except BaseException:
                cancel.set()
                raise

    # tables, gate, files
    result = {"policy": str(policy_path), "code_version": code_version(),
              "versions": environment(),
              "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "options": {k: (str(v) if isinstance(v, Path) else v)
                          for k, v in vars(args).items()},
              "targets": {"seeded": args.targets, "seed": args.seed, "fig9": len(fig9)},
              "settings": [_setting_record("sim", "(a) simulator", None, sim_seeded, None,
                                           "complete", None)]}
    per_setting = {"sim": sim_all}
    for run in runs:
        done = [e for e in run.episodes if e.index in seeded]
        label = "(b) HIL" if run.setting.nominal else f"(c) {run.setting.name}"
        result["settings"].append(_setting_record(run.setting.name, label,
                                                  run.setting.mismatch, done, sim_seeded,
                                                  run.status, run))
        per_setting[run.setting.name] = run.episodes
    nominal = result["settings"][1]
    verdict = stats.gate(nominal["gap"], args.threshold, args.min_success, args.targets,
                         args.min_targets if args.min_targets is not None else args.targets)
    broken = [r for r in runs if r.status in ("error", "no link")]
    result["gate"] = verdict
    result["wall_s"] = round(time.monotonic() - started, 2)
    out = args.out
    files = [report.write_json(out / "transfer.json", result),
             report.write_csv(out / "transfer.csv", result),
             report.write_episodes_csv(out / "episodes.csv", plan, per_setting)]
    md = out / "transfer.md"
    md.write_text(f"# Transfer test: {policy_path.name}\n\n{args.targets} seeded targets "
                  f"(seed {args.seed}), {'greedy' if args.greedy else 'sampled'} actions, "
                  f"95 % intervals; Δ = HIL − simulator, paired per target.\n\n"
                  f"{report.markdown_table(result)}\n\nGate: "
                  f"{'passed' if verdict['passed'] else 'FAILED: ' + '; '.join(verdict['reasons'])}"
                  f"\n")
    files.append(md)
    if fig9:
        window = goal_window(params)
        for run in runs:
            name = "sim_vs_hil" if run.setting.nominal else f"sim_vs_{run.setting.slug}"
            hil_label = "HIL" if run.setting.nominal else run.setting.name
            files.append(report.fig9_overlay(
                out / f"fig9_{name}.png", plan, sim_all, run.episodes, hil_label,
                f"{policy_path.name}: fast simulator (solid), {hil_label} (dashed)", window))
    print(report.text_table(result))
    print(f"wrote {', '.join(str(f) for f in files)}")
    if nominal["status"] == "no link":
        return fail(PROG, f"the HIL link never came up: {runs[0].error}", EXIT_NO_LINK)
    if not verdict["passed"]:
        print(f"{PROG}: gate FAILED: {'; '.join(verdict['reasons'])}", flush=True)
        return EXIT_FAILURE
    if broken:
        print(f"{PROG}: gate passed, but HIL runs broke: "
              f"{'; '.join(f'{r.setting.name}: {r.error}' for r in broken)}", flush=True)
        return EXIT_FAILURE
    print(f"{PROG}: gate passed: HIL success {100 * verdict['hil_success_rate']:.1f} % >= "
          f"{100 * verdict['required_success_rate']:.1f} % ({args.threshold:g} x simulator "
          f"{100 * verdict['sim_success_rate']:.1f} %, minimum {100 * args.min_success:.0f} %) "
          f"on {verdict['targets_judged']}/{args.targets} targets "
          f"in {result['wall_s']:.0f} s", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
