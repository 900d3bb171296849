"""What a garbi-train run writes beside its policy, shared by the OLPOMDP path
(``train.cli``) and the other learners (``train.learners.train``): the binned learning
curve, the best run, and the command line and peak memory for ``summary.json``. Here, not
in ``train.cli``, so that the learners need not import the command that imports them."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from garbi_hil.train import runner

PROG = "garbi-train"


def curve_rows(exp: runner.Experiment, bin_size: int) -> tuple[list[dict], dict]:
    rows, curves = [], {}
    for bi, beta in enumerate(exp.betas):
        per_run = runner.binned(exp.returns[bi], bin_size)  # runs x bins
        mean = per_run.mean(axis=0)
        std = per_run.std(axis=0, ddof=1) if per_run.shape[0] > 1 else np.zeros_like(mean)
        p10, p90 = np.percentile(per_run, [10, 90], axis=0)
        episode = (np.arange(per_run.shape[1]) + 1) * bin_size
        for j in range(per_run.shape[1]):
            rows.append({"beta": beta, "episode": int(episode[j]), "mean": round(mean[j], 3),
                         "std": round(std[j], 3), "p10": round(p10[j], 3),
                         "p90": round(p90[j], 3)})
        curves[beta] = {"episode": episode, "mean": mean, "low": p10, "high": p90}
    return rows, curves


def write_curve_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def best_run(exp: runner.Experiment, window: int = 1000) -> tuple[int, int, float]:
    w = min(window, exp.returns.shape[-1])
    finals = exp.returns[:, :, -w:].astype(np.float64).mean(axis=2)
    bi, r = np.unravel_index(int(np.argmax(finals)), finals.shape)
    return int(bi), int(r), float(finals[bi, r])


def peak_rss_mib() -> float:
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def argv_text(args: list[str]) -> list[str]:
    return [a if a and " " not in a else repr(a) for a in args]
