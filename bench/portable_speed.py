"""The trainer kernel with portable_math against the same kernel with the C library.

Before issue 16 the kernel called glibc's exp, expm1, atan2, asin, log, cos and sin, whose
last bits depend on the CPU (glibc picks an FMA or an SSE2 variant at load time); now it
calls ``garbi_hil.core.portable_math``, which gives the same bits everywhere. This bench
runs both on the same work in the same process, one thread each, timed in alternation
``--rounds`` times: ``--runs`` seeded runs of ``--episodes`` episodes of ``--variant`` with
betas cycling through 0.95, 0.96, 0.97. The C-library kernel is ``garbi_hil/train/kernel.py``
at commit ``--baseline`` (default 6bcea20, the last one), read with ``git show`` and loaded
as a temporary module with numba's cache off. The results differ in the last bits, so
they are not compared; the bench prints the best rate of each, their ratio and the median
of the per-round ratios, with the machine, and writes them as JSON with ``--json FILE``.

Run:  .venv/bin/python -m bench.portable_speed [--variant entropy] [--json out.json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # idle BLAS threads spin otherwise

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from bench.kernel_versions import best_and_median, load_kernel, work  # noqa: E402
from garbi_hil.io.provenance import write_result  # noqa: E402
from garbi_hil.train import kernel  # noqa: E402


def load_libm_kernel(commit: str):
    """kernel.py as it was at ``commit`` (a multi-lane kernel), compiled fresh."""
    return load_kernel(commit, needs=("def train_runs(", "_libm("),
                       what="multi-lane kernel with C-library calls")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=2 * kernel.LANES)
    ap.add_argument("--episodes", type=int, default=200, help="episodes per run")
    ap.add_argument("--rounds", type=int, default=5, help="alternating timed rounds")
    ap.add_argument("--variant", default="faithful")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--baseline", default="6bcea20", help="commit of the C-library kernel")
    ap.add_argument("--json", type=Path, help="write the results to this file")
    args = ap.parse_args(argv)

    kernels = {"libm": work(load_libm_kernel(args.baseline), args.variant, args.runs,
                            args.episodes, args.seed),
               "portable": work(kernel, args.variant, args.runs, args.episodes, args.seed)}
    for run in kernels.values():
        run(1)  # compile
    rounds = []
    for i in range(args.rounds):
        order = ("libm", "portable") if i % 2 == 0 else ("portable", "libm")
        rates = {}
        for name in order:
            start, cpu = time.perf_counter(), time.thread_time()
            steps, _ = kernels[name]()
            rates[name] = (steps / (time.perf_counter() - start),
                           steps / (time.thread_time() - cpu))
        rounds.append({"libm_steps_per_s": rates["libm"][0],
                       "portable_steps_per_s": rates["portable"][0],
                       "libm_steps_per_cpu_s": rates["libm"][1],
                       "portable_steps_per_cpu_s": rates["portable"][1]})
        print(f"round {i + 1}: libm {rates['libm'][0] / 1e6:6.2f} M/s  portable "
              f"{rates['portable'][0] / 1e6:6.2f} M/s  (CPU time: {rates['libm'][1] / 1e6:6.2f}"
              f" / {rates['portable'][1] / 1e6:6.2f} M/s)", flush=True)
    best, median = best_and_median(rounds, "libm", "portable")
    print(f"{args.variant}: libm {best['libm'] / 1e6:.2f}, portable {best['portable'] / 1e6:.2f} "
          f"M agent-steps per CPU-second (best of {args.rounds}); ratio portable/libm "
          f"{best['portable'] / best['libm']:.2f} (best), {median:.2f} (median of rounds)")
    if args.json:
        write_result(args.json, "portable_speed", sys.argv[1:] if argv is None else argv,
                     {"config": vars(args) | {"json": str(args.json)}, "rounds": rounds},
                     [{"figure": f"portable/libm kernel speed ({args.variant})",
                       "value": round(best["portable"] / best["libm"], 3), "target": None}])


if __name__ == "__main__":
    main()
