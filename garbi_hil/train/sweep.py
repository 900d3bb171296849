"""``garbi-sweep``: many training set-ups, one table and one plot, resumable.

A grid over variant x alpha x beta x kappa (the entropy weight), or an Optuna search over
alpha, beta and kappa for one variant. Every cell is ``--runs`` seeded runs of
``--episodes`` episodes (common random numbers: run r of every cell uses the same seed),
on threads or, with ``--ray [ADDRESS]``, as Ray tasks on a cluster. Each finished cell is
written to ``OUT/cells/<id>.json`` at once; a rerun with the same ``--out`` skips every
cell already there, so an interrupted sweep resumes where it stopped. A cell file that is
not usable (cut short, not JSON, nested too deep, a field of the wrong type, larger than a
cell can be) is trained again, with a warning, and counted in ``sweep.json``
(``cells_recomputed``); one that is not a regular file (a directory, a FIFO) is neither read
nor replaced: the sweep stops with one line before it trains.

    garbi-sweep --variant open-choices entropy --alpha 1e-4 3e-4 --beta 0.95 0.97 \\
        --entropy 0 0.3 --runs 8 --episodes 20000 --out runs/sweep
    garbi-sweep --variant entropy --optuna 30 --runs 4 --episodes 10000 --out runs/tpe

Exit codes: 0 done, 1 interrupted or failed while running, 2 bad arguments, Ray
unreachable, or a cell or output path in OUT that is not a regular file (``OUT/cells`` not
a directory).
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import sys
import tempfile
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
from garbi_hil.io.atomic import (
    UnreadableFile,
    UnsafeSaveTarget,
    atomic_save,
    read_regular_file,
    save_target,
)
from garbi_hil.io.provenance import code_version, environment
from garbi_hil.review.fields import integer, number
from garbi_hil.train import runner
from garbi_hil.train.variants import VARIANTS, get_variant, with_overrides

PROG = "garbi-sweep"
CSV_FIELDS = ["cell", "variant", "alpha", "beta", "kappa", "runs", "episodes", "seed",
              "final_mean_return", "final_std_across_runs", "final_success_rate",
              "episodes_to_minus_50", "runs_final_above_minus_50", "wall_time_s"]


def cell_key(variant: str, alpha: float, beta: float, kappa: float, runs: int,
             episodes: int, seed: int, bin_size: int) -> dict:
    return {"variant": variant, "alpha": float(alpha), "beta": float(beta),
            "kappa": float(kappa), "runs": runs, "episodes": episodes, "seed": seed,
            "bin_size": bin_size}


def cell_id(key: dict) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]


def run_cell(key: dict, ray_address: str | None, jobs: int, progress=None) -> dict:
    """Train one cell and summarise it (what goes into ``cells/<id>.json``)."""
    variant = with_overrides(get_variant(key["variant"]), alpha=key["alpha"],
                             entropy_weight=key["kappa"])
    args = ((key["beta"],), key["runs"], key["episodes"], key["seed"], variant.params,
            variant.learner, variant.policy)
    if ray_address is not None:
        from garbi_hil.train.distributed import run_experiment_ray
        exp = run_experiment_ray(*args, address=ray_address, progress=progress)
    else:
        exp = runner.run_experiment(*args, jobs=jobs, progress=progress)
    summary = runner.beta_summary(exp.returns[0], exp.steps[0], exp.successes[0],
                                  key["bin_size"])
    curve = runner.binned(exp.returns[0], key["bin_size"]).mean(axis=0)
    final = exp.returns[0, :, -summary["final_window_episodes"]:].astype(np.float64)
    return {"key": key, "cell": cell_id(key), "summary": summary,
            "final_per_run": [float(v) for v in final.mean(axis=1)],
            "curve": [float(v) for v in curve], "learner": asdict(variant.learner),
            "policy": asdict(variant.policy), "wall_time_s": round(exp.wall_time_s, 2),
            "code_version": code_version()}


CELL_BASE_BYTES = 1 << 20
"""A cell file's size, beyond its lists: key, summary, settings (a few kB in practice)."""
CELL_BYTES_PER_NUMBER = 64
"""Room per number of its curve and per-run list (``indent=1`` JSON takes about 25)."""


def cell_bytes_limit(key: dict) -> int:
    """The largest cell file that can be a cell of ``key``: a larger one (a link to some
    huge file) is not read at all."""
    numbers = key["episodes"] // key["bin_size"] + key["runs"]
    return CELL_BASE_BYTES + CELL_BYTES_PER_NUMBER * numbers


class BadCellFile(CommandError):
    """A cell path that is a directory, FIFO, device or socket: not a file this sweep
    wrote, so it is neither read nor replaced (exit 2)."""


def _numbers(value, count: int | None = None) -> bool:
    return (isinstance(value, list) and (count is None or len(value) == count)
            and all(number(v) is not None for v in value))


def cell_problem(done, key: dict) -> str | None:
    """Why ``done`` (a parsed cell file) is not a finished cell of ``key``, or None. Checks
    every field the table, the plot and the progress lines use, by type."""
    if not isinstance(done, dict):
        return "not a JSON object"
    if done.get("key") != key or done.get("cell") != cell_id(key):
        return "not this cell (another key)"
    summary = done.get("summary")
    if not isinstance(summary, dict):
        return "no summary object"
    for name in ("final_mean_return", "final_std_across_runs", "final_success_rate"):
        if number(summary.get(name)) is None:
            return f"summary.{name} is not a finite number"
    if integer(summary.get("runs_final_above_minus_50"), -1) < 0:
        return "summary.runs_final_above_minus_50 is not a count"
    reach = summary.get("episodes_to_minus_50")
    if reach is not None and integer(reach, -1) < 0:
        return "summary.episodes_to_minus_50 is not an episode count or null"
    if not _numbers(done.get("curve"), key["episodes"] // key["bin_size"]):
        return "curve is not a list of one finite number per bin"
    if not _numbers(done.get("final_per_run"), key["runs"]):
        return "final_per_run is not a list of one finite number per run"
    wall = number(done.get("wall_time_s"))
    if wall is None or wall < 0:
        return "wall_time_s is not a duration"
    return None


def load_cell(path: Path, key: dict) -> tuple[dict | None, str | None]:
    """A finished cell from an earlier run: (cell, None) if it is there, whole and this
    cell; (None, None) if there is none; (None, why) if the file is unusable, to be
    recomputed. Never blocks (a FIFO) or reads a file larger than a cell can be (a link to
    a huge file). BadCellFile if the path is not a regular file."""
    try:
        data = read_regular_file(path, cell_bytes_limit(key))
    except UnreadableFile as exc:
        if exc.why == "missing":
            return None, None
        if exc.why == "not regular":
            raise BadCellFile(f"{exc}, so not a cell: it is neither read nor replaced; "
                              "move it away and rerun") from None
        return None, str(exc).removeprefix(f"{path}: ")
    try:
        done = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        return None, "not UTF-8 text"
    except RecursionError:
        return None, "JSON nested too deep"
    except ValueError as exc:
        return None, f"not JSON ({exc})"
    problem = cell_problem(done, key)
    return (None, problem) if problem else (done, None)


def save_cell(path: Path, result: dict) -> None:
    """Atomically and durably (a cell can be hours of training). A symbolic link at
    ``path`` (a cell that could not be read) is replaced, not written through: what it
    points to is not the sweep's to overwrite."""
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(result, indent=1) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(name, path)
    except BaseException as exc:
        Path(name).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise CommandError(f"cannot save {path}: {exc.strerror or exc}",
                               EXIT_FAILURE) from exc
        raise


class Sweep:
    def __init__(self, args):
        self.args = args
        self.cells_dir = args.out / "cells"
        if self.cells_dir.exists() and not self.cells_dir.is_dir():
            raise CommandError(f"{self.cells_dir} exists and is not a directory (the "
                               "finished cells go there); move it away or choose another "
                               "--out")
        try:
            self.cells_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CommandError(f"cannot create {self.cells_dir}: {exc.strerror or exc}"
                               ) from exc
        self.results: list[dict] = []
        self.reused = 0
        self.recomputed = 0  # cell files that were there but unusable
        self.bar = tqdm(total=0, unit="ep", unit_scale=True, disable=args.quiet,
                        file=sys.stderr, smoothing=0.1)

    def key(self, variant: str, alpha: float, beta: float, kappa: float) -> dict:
        a = self.args
        return cell_key(variant, alpha, beta, kappa, a.runs, a.episodes, a.seed, a.bin_size)

    def path(self, key: dict) -> Path:
        return self.cells_dir / f"{cell_id(key)}.json"

    def cell(self, variant: str, alpha: float, beta: float, kappa: float) -> dict:
        a = self.args
        key = self.key(variant, alpha, beta, kappa)
        path = self.path(key)
        done, problem = load_cell(path, key)
        if problem is not None:
            self.recomputed += 1
            tqdm.write(f"{PROG}: warning: {path}: {problem}; training the cell again",
                       file=sys.stderr)
        if done is not None:
            self.reused += 1
        else:
            self.bar.total += a.runs * a.episodes
            self.bar.refresh()
            done = run_cell(key, a.ray, a.jobs, self.bar.update)
            save_cell(path, done)
        self.results.append(done)
        s = done["summary"]
        tqdm.write(f"{PROG}: {variant} alpha {alpha:g} beta {beta:g} kappa {kappa:g}: final "
                   f"{s['final_mean_return']:.1f} ± {s['final_std_across_runs']:.1f}, "
                   f"success {100 * s['final_success_rate']:.1f} %", file=sys.stderr)
        return done


def grid(sweep: Sweep) -> None:
    a = sweep.args
    cells = []
    for variant in a.variant:
        base = get_variant(variant)
        alphas = a.alpha or [base.learner.alpha]
        kappas = a.entropy if a.entropy is not None else [base.learner.entropy_weight]
        cells += [(variant, alpha, beta, kappa) for alpha in alphas for beta in a.beta
                  for kappa in kappas]
    for cell in cells:  # a stray directory or FIFO stops the sweep before it trains
        path = sweep.path(sweep.key(*cell))
        if os.path.lexists(path) and not path.is_file():
            load_cell(path, sweep.key(*cell))  # says what it is (BadCellFile)
    for cell in cells:
        sweep.cell(*cell)


def optuna_search(sweep: Sweep) -> dict:
    try:
        import optuna
    except ImportError as exc:
        raise CommandError("--optuna needs Optuna: pip install 'garbi-hil[distributed]'"
                           ) from exc
    a = sweep.args
    if len(a.variant) != 1:
        raise CommandError("--optuna searches one --variant")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    from sqlalchemy.exc import SQLAlchemyError

    db = a.out / "optuna.db"
    try:
        study = optuna.create_study(study_name="garbi-sweep", storage=f"sqlite:///"
                                    f"{db.resolve()}", load_if_exists=True,
                                    direction="maximize")
        finished = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    except (SQLAlchemyError, optuna.exceptions.OptunaError, ValueError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CommandError(f"{db}: not a study this sweep can resume ({reason}); move it "
                           "away to start a new search") from exc
    # A resumed search must not replay its first proposals: the sampler's seed moves on
    # with the trials already done (and stays reproducible for the same history).
    study.sampler = optuna.samplers.TPESampler(seed=a.seed + len(finished))
    lo_a, hi_a = a.alpha_range
    lo_b, hi_b = a.beta_range
    lo_k, hi_k = a.entropy_range

    def objective(trial) -> float:
        alpha = trial.suggest_float("alpha", lo_a, hi_a, log=True)
        beta = trial.suggest_float("beta", lo_b, hi_b)
        kappa = trial.suggest_float("kappa", lo_k, hi_k)
        return sweep.cell(a.variant[0], alpha, beta, kappa)["summary"]["final_mean_return"]

    for t in finished:  # the finished trials' cells go into the table as well
        p = t.params
        values = [number(p.get(name)) for name in ("alpha", "beta", "kappa")]
        if None in values:
            tqdm.write(f"{PROG}: warning: {db}: trial {t.number} has no alpha, beta and "
                       "kappa; left out of the table", file=sys.stderr)
            continue
        sweep.cell(a.variant[0], *values)
    study.optimize(objective, n_trials=max(0, a.optuna - len(finished)))
    return {"best_params": study.best_params, "best_value": study.best_value,
            "trials": len(study.trials)}


def table_rows(results: list[dict]) -> list[dict]:
    rows = []
    for r in results:
        k, s = r["key"], r["summary"]
        rows.append({"cell": r["cell"], "variant": k["variant"], "alpha": k["alpha"],
                     "beta": k["beta"], "kappa": k["kappa"], "runs": k["runs"],
                     "episodes": k["episodes"], "seed": k["seed"],
                     "final_mean_return": s["final_mean_return"],
                     "final_std_across_runs": s["final_std_across_runs"],
                     "final_success_rate": s["final_success_rate"],
                     "episodes_to_minus_50": s["episodes_to_minus_50"],
                     "runs_final_above_minus_50": s["runs_final_above_minus_50"],
                     "wall_time_s": r["wall_time_s"]})
    return rows


def plot(path, results: list[dict], bin_size: int):
    """The figure, as PNG, into ``path`` (a file name or an open binary file)."""
    from garbi_hil.view.plots import plt
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.8), dpi=110,
                                      gridspec_kw={"width_ratios": [3, 2]})
    order = sorted(results, key=lambda r: r["summary"]["final_mean_return"])
    labels = [f"{r['key']['variant']} α={r['key']['alpha']:.2g} β={r['key']['beta']:.3g} "
              f"κ={r['key']['kappa']:.2g}" for r in order]
    for r, label in zip(order[-8:], labels[-8:], strict=True):  # the best 8 curves
        x = (np.arange(len(r["curve"])) + 1) * bin_size
        left.plot(x, r["curve"], lw=1.0, label=label)
    left.axhline(-40.0, color="0.4", ls="--", lw=0.8, label="paper's best ≈ -40")
    left.set_xlabel("episode")
    left.set_ylabel(f"return (mean over runs, bins of {bin_size})")
    left.set_title("learning curves of the best cells", fontsize=10)
    left.legend(fontsize=6, loc="lower right")
    y = np.arange(len(order))
    right.errorbar([r["summary"]["final_mean_return"] for r in order], y,
                   xerr=[r["summary"]["final_std_across_runs"] for r in order], fmt="o",
                   ms=4, capsize=2, color="C0")
    right.axvline(-40.0, color="0.4", ls="--", lw=0.8)
    right.grid(axis="x", alpha=0.3)
    right.set_yticks(y, labels, fontsize=6)
    right.set_xlabel("final return (mean ± sd across runs)")
    right.set_title("every cell", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
    return path


def build_parser() -> OneLineParser:
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0],
                      epilog="Exit codes: 0 done, 1 failed or interrupted while running, "
                             "2 bad arguments, Ray unreachable, or a cell or output path in "
                             "OUT that is not a regular file.")
    p.add_argument("--variant", nargs="+", choices=sorted(VARIANTS), default=["entropy"],
                   help="training set-ups [entropy]")
    p.add_argument("--alpha", type=positive_float, nargs="+", default=None,
                   help="grid of step sizes [each variant's]")
    p.add_argument("--beta", type=unit_interval, nargs="+", default=[0.95],
                   help="grid of trace discounts [0.95]")
    p.add_argument("--entropy", type=float, nargs="+", default=None, metavar="KAPPA",
                   help="grid of entropy weights [each variant's]")
    p.add_argument("--optuna", type=positive_int, default=None, metavar="TRIALS",
                   help="instead of a grid: an Optuna (TPE) search of this many trials over "
                        "--alpha-range, --beta-range, --entropy-range for one --variant; "
                        "resumes from OUT/optuna.db")
    p.add_argument("--alpha-range", type=positive_float, nargs=2, default=(1e-5, 1e-2),
                   metavar=("LO", "HI"), help="Optuna: log-uniform [1e-5 1e-2]")
    p.add_argument("--beta-range", type=unit_interval, nargs=2, default=(0.9, 0.99),
                   metavar=("LO", "HI"), help="Optuna: uniform [0.9 0.99]")
    p.add_argument("--entropy-range", type=float, nargs=2, default=(0.0, 1.0),
                   metavar=("LO", "HI"), help="Optuna: uniform [0 1]")
    p.add_argument("--runs", type=positive_int, default=8, help="runs per cell [%(default)s]")
    p.add_argument("--episodes", type=positive_int, default=20_000,
                   help="episodes per run [%(default)s]")
    p.add_argument("--seed", type=int, default=0, help="base seed of every cell [%(default)s]")
    p.add_argument("--bin-size", type=positive_int, default=40,
                   help="episodes per bin of the curves [%(default)s]")
    p.add_argument("--jobs", type=int, default=0, help="threads without --ray, 0 = all cores")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the runs as Ray tasks: alone, a private local instance; 'auto' "
                        "joins this machine's cluster; or HOST:6379 / ray://HOST:10001")
    p.add_argument("--out", type=Path, default=Path("runs/sweep"),
                   help="output directory (reused cells live in OUT/cells) [%(default)s]")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return sweep_main(args, argv)
    except GarbiError as exc:  # CommandError, or a library error (a file refused): one line
        return fail(PROG, str(exc), exit_code(exc))
    except KeyboardInterrupt:
        return fail(PROG, "interrupted; finished cells are kept in OUT/cells", EXIT_FAILURE)


def sweep_main(args, argv: list[str]) -> int:
    if args.bin_size > args.episodes:
        raise CommandError("--bin-size is larger than --episodes")
    for name, (lo, hi) in (("--alpha-range", args.alpha_range),
                           ("--beta-range", args.beta_range),
                           ("--entropy-range", args.entropy_range)):
        if not lo < hi:
            raise CommandError(f"{name}: LO must be below HI")
    if args.entropy is not None and any(k < 0 for k in args.entropy):
        raise CommandError("--entropy weights must be non-negative")
    prepare_out(args.out)
    outputs = ["sweep.csv", "sweep.json", "sweep.png"] + (["optuna.db"] if args.optuna
                                                           else [])
    for name in outputs:  # found now, not after the sweep has run
        try:
            save_target(args.out / name)
        except UnsafeSaveTarget as exc:
            raise CommandError(str(exc)) from exc
    if args.ray is not None:
        from garbi_hil.train.distributed import RayUnavailable, connect
        try:
            connect(args.ray)
        except RayUnavailable as exc:
            raise CommandError(str(exc), EXIT_USAGE) from exc
    started = time.time()
    sweep = Sweep(args)
    search = optuna_search(sweep) if args.optuna else None
    if not args.optuna:
        grid(sweep)
    sweep.bar.close()
    rows = table_rows(sweep.results)
    meta = {"command": " ".join([PROG, *argv]), "argv": argv, "code_version": code_version(),
            "environment": environment(), "backend": f"ray {args.ray}" if args.ray else
            f"threads ({runner.available_jobs(args.jobs)})", "cells": len(rows),
            "cells_reused": sweep.reused, "cells_recomputed": sweep.recomputed,
            "optuna": search, "rows": rows, "wall_time_s": round(time.time() - started, 2)}
    try:
        with atomic_save(args.out / "sweep.csv", "w", durable=False, newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            writer.writeheader()
            writer.writerows(rows)
        with atomic_save(args.out / "sweep.json", "w", durable=False) as f:
            f.write(json.dumps(meta, indent=2) + "\n")
        with atomic_save(args.out / "sweep.png", "wb", durable=False) as f:
            plot(f, sweep.results, args.bin_size)
    except OSError as exc:  # UnsafeSaveTarget too: replaced by a FIFO while it ran
        raise CommandError(f"cannot write the results into {args.out}: "
                           f"{exc.strerror or exc} (the cells are kept in {sweep.cells_dir})",
                           EXIT_FAILURE) from exc
    best = max(rows, key=lambda r: r["final_mean_return"])
    recomputed = f", {sweep.recomputed} unusable and trained again" if sweep.recomputed else ""
    print(f"{PROG}: {len(rows)} cells ({sweep.reused} reused{recomputed}); best: {best['variant']} "
          f"alpha {best['alpha']:g} beta {best['beta']:g} kappa {best['kappa']:g} -> "
          f"{best['final_mean_return']:.1f}; wrote {args.out}/{{sweep.csv,sweep.json,"
          f"sweep.png,cells/}}", flush=True)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
