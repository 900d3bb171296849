"""The committed peer comparison restated with tests that fit it (issue 19 §1, item 1).

The peers' results (``docs/results/peers``) are one evaluation stream per seed, five seeds per
learner, unpaired: so the only honest comparison of seed-level means is an unpaired test
(Welch's t and Mann-Whitney U), and with five seeds a stuck PPO seed makes every test weak.

    python -m studies.protocol.peers_unpaired
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from scipy import stats as tests

from garbi_hil import stats

PEERS = Path(__file__).resolve().parents[1] / "docs/results/peers"


def ppo_finals(summary: dict, env_steps: int) -> np.ndarray:
    return np.array([r["final"]["mean_return"] for r in summary["peer_runs"]
                     if r["algo"] == "ppo" and r["env_steps"] == env_steps])


def olpomdp_finals(rows: list[dict], variant: str, episodes: int) -> np.ndarray:
    return np.array([float(r["eval_greedy_return"]) for r in rows
                     if r["variant"] == variant and int(r["episodes"]) == episodes])


def compare(a: np.ndarray, b: np.ndarray) -> dict:
    return {"a": stats.seed_summary(a), "b": stats.seed_summary(b),
            "welch_p": float(tests.ttest_ind(a, b, equal_var=False).pvalue),
            "mann_whitney_p": float(tests.mannwhitneyu(a, b).pvalue)}


def main() -> int:
    summary = json.loads((PEERS / "summary.json").read_text())
    with (PEERS / "olpomdp.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    ppo = ppo_finals(summary, 2_015_232)
    for label, variant, episodes in (("entropy OLPOMDP, 100k episodes", "entropy", 100_000),
                                     ("entropy OLPOMDP, 1.6 M episodes",
                                      "entropy to 1.6 M episodes", 1_600_000)):
        got = compare(olpomdp_finals(rows, variant, episodes), ppo)
        a, b = got["a"], got["b"]
        print(f"{label}: mean {a['mean']:.2f} median {a['median']:.2f} | SB3 PPO 2 M: mean "
              f"{b['mean']:.2f} median {b['median']:.2f} (t95 {stats.t_interval(ppo)}) | "
              f"Welch p {got['welch_p']:.2f}, Mann-Whitney p {got['mann_whitney_p']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
