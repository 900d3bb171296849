"""make demo: the main job on embedded defaults, in under a minute.

Trains briefly with the fast trainer, evaluates the shipped policy in the fast simulator and
writes the Fig. 8 and Fig. 9 style plots to out/demo/.
"""

from __future__ import annotations

import sys
from pathlib import Path

from garbi_hil.train import cli as train_cli
from garbi_hil.train import evaluate_cli

OUT = Path("out/demo")


def main() -> int:
    print("== 1/2 fast trainer: 8 runs x 4,000 episodes (the paper uses 100 x 100,000)")
    code = train_cli.main(["--runs", "8", "--episodes", "4000", "--beta", "0.95", "0.97",
                           "--eval-episodes", "200", "--seed", "1", "--out", str(OUT / "train"),
                           "--quiet"])
    if code:
        return code
    print("== 2/2 the shipped policy in the fast simulator")
    return evaluate_cli.main(["--episodes", "1000", "--out", str(OUT / "eval")])


if __name__ == "__main__":
    sys.exit(main())
