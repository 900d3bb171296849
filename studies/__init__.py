"""Research studies over the product: each study reads the product's public functions, runs,
and writes small result files under docs/results/. Nothing in garbi_hil imports a study.

Run a study from the repository root: ``python -m studies.<name> --help``.
"""
