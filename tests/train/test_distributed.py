"""Runs as Ray tasks on a real two-node cluster (on this machine), and garbi-sweep.

``ray.cluster_utils.Cluster`` starts a head node and a worker node as separate raylet
processes, so tasks really are scheduled across nodes. The results must equal the thread
runner's bit for bit: same seeds, same kernel.
"""

from __future__ import annotations

import contextlib
import csv
import json

import numpy as np
import pytest

from garbi_hil.train import runner, sweep
from garbi_hil.train.variants import get_variant

ray = pytest.importorskip("ray", reason="Ray is in the 'distributed' extra (make installs it)")
from ray.cluster_utils import Cluster  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1,
                                                      "include_dashboard": False})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    ray.init(address=c.address, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    try:
        yield c
    finally:
        ray.shutdown()
        c.shutdown()


@pytest.mark.timeout(240)
def test_ray_runs_equal_the_thread_runner_bit_for_bit(cluster):
    from garbi_hil.train.distributed import run_experiment_ray
    assert len([n for n in ray.nodes() if n["Alive"]]) == 2
    v = get_variant("entropy")
    args = ((0.95, 0.97), 3, 150, 5, v.params, v.learner, v.policy)
    threads = runner.run_experiment(*args, jobs=2)
    tasks = run_experiment_ray(*args, address=cluster.address)
    for name in ("returns", "steps", "successes", "thetas"):
        assert np.array_equal(getattr(threads, name), getattr(tasks, name)), name
    assert tasks.seeds == threads.seeds
    assert tasks.returns.std() > 0  # real episodes, not zeros


@pytest.mark.timeout(240)
def test_sweep_on_the_cluster_matches_threads_and_resumes(cluster, tmp_path, capsys):
    common = ["--variant", "open-choices", "entropy", "--beta", "0.95", "--runs", "2",
              "--episodes", "120", "--bin-size", "20", "--seed", "3", "--quiet"]
    on_ray, on_threads = tmp_path / "ray", tmp_path / "threads"
    assert sweep.main([*common, "--ray", cluster.address, "--out", str(on_ray)]) == 0
    assert sweep.main([*common, "--out", str(on_threads)]) == 0

    def table(folder):
        with (folder / "sweep.csv").open() as f:
            rows = list(csv.DictReader(f))
        for r in rows:
            r.pop("wall_time_s")
        return rows

    assert table(on_ray) == table(on_threads)
    rows = table(on_ray)
    assert [r["variant"] for r in rows] == ["open-choices", "entropy"]
    assert [float(r["kappa"]) for r in rows] == [0.0, 0.3]
    meta = json.loads((on_ray / "sweep.json").read_text())
    assert meta["cells"] == 2 and meta["cells_reused"] == 0 and meta["argv"][-1] == str(on_ray)
    assert (on_ray / "sweep.png").read_bytes()[:4] == b"\x89PNG"
    # the cell's numbers are the thread runner's
    cell = json.loads(next((on_threads / "cells").glob("*.json")).read_text())
    v = sweep.with_overrides(get_variant(cell["key"]["variant"]),
                             entropy_weight=cell["key"]["kappa"])
    exp = runner.run_experiment((0.95,), 2, 120, 3, v.params, v.learner, v.policy, jobs=1)
    final = exp.returns[0, :, -cell["summary"]["final_window_episodes"]:].astype(float)
    assert cell["final_per_run"] == [float(x) for x in final.mean(axis=1)]
    # resume: a third cell is added, the two finished ones are not rerun
    capsys.readouterr()
    assert sweep.main([*common, "--beta", "0.95", "0.97", "--out", str(on_threads)]) == 0
    meta = json.loads((on_threads / "sweep.json").read_text())
    assert meta["cells"] == 4 and meta["cells_reused"] == 2
    assert "4 cells (2 reused)" in capsys.readouterr().out


@pytest.mark.timeout(240)
def test_garbi_train_on_ray_writes_the_same_results(cluster, tmp_path):
    from garbi_hil.train import cli
    common = ["--variant", "entropy", "--runs", "2", "--episodes", "100", "--bin-size", "20",
              "--eval-episodes", "20", "--seed", "8", "--quiet"]
    assert cli.main([*common, "--ray", cluster.address, "--out", str(tmp_path / "r")]) == 0
    assert cli.main([*common, "--out", str(tmp_path / "t")]) == 0
    for name in ("returns.npy", "steps.npy", "final_thetas.npy"):
        assert np.array_equal(np.load(tmp_path / "r" / name), np.load(tmp_path / "t" / name))
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["config"]["backend"] == f"Ray ({cluster.address})"


def test_sweep_usage_errors_are_one_line(tmp_path, capsys):
    for args in (["--episodes", "10", "--bin-size", "40"], ["--beta-range", "0.99", "0.9",
                                                            "--optuna", "2"],
                 ["--entropy", "-1"], ["--variant", "nope"]):
        with pytest.raises(SystemExit) if "nope" in args else contextlib.nullcontext():
            code = sweep.main([*args, "--out", str(tmp_path / "o"), "--quiet"])
            assert code == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
