"""Timing benchmarks: each script measures side by side in one run and prints the ratio.

Run one from the repository root with the package installed (``make venv``):
``python -m bench.<name> --help``. A bench that reuses another's measurement imports it as
``bench.<name>``; ``python -m bench.tables`` puts the recorded figures into the docs.
"""
