"""The adapt study (studies/adapt) on a tiny budget: a fixed and a learning lockstep dive under
a mismatch preset (real emulator, real agent, real MCAP read back), their files, and that learning
really moved the weights away from the shipped policy's."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from garbi_hil.io.policy_file import load_policy, shipped_policy_path
from studies.adapt import dives as adapt
from studies.adapt import report as adapt_report
from studies.adapt import run as adapt_run


@pytest.mark.timeout(90)
def test_fixed_and_learning_dives_and_report(tmp_path):
    out = tmp_path / "runs"
    dives = [adapt.Dive("adapt", "heavy", 3, False, None, 5),
             adapt.Dive("adapt", "heavy", 3, True, None, 5)]
    records = adapt_run.run_all(dives, out, jobs=2, time_limit_s=60, say=lambda s: None)
    assert [r["status"] for r in records] == ["complete", "complete"], records
    for dive in dives:
        folder = dive.folder(out)
        with open(folder / "episodes.csv", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        assert tuple(rows[0]) == adapt.EPISODE_FIELDS
        assert [int(r["episode"]) for r in rows] == list(range(5))
        assert all(float(r["return"]) <= 0 and int(r["steps"]) >= 1 for r in rows)
        assert not (folder / "dive.mcap").exists(), "the MCAP log should be deleted"
        assert json.loads((folder / "dive.json").read_text())["episodes_run"] == 5
    learned = records[1]
    shipped = load_policy(shipped_policy_path()).theta
    final = load_policy(dives[1].folder(out) / "final.npz")
    np.testing.assert_allclose(learned["theta_initial"], shipped)
    assert not np.allclose(final.theta, shipped), "learning did not change the weights"
    assert learned["theta_change_norm"] > 0 and learned["learner"]["alpha"] == 1e-4
    assert learned["steps_learned"] == learned["steps"] > 0
    assert "theta_final" not in records[0]

    # A second call finds the dives done and does not run them again.
    again = adapt_run.run_dive(dives[0], out, time_limit_s=0.001)
    assert again == records[0]

    results = tmp_path / "results"
    summary = adapt_report.report(out, results, results / "summary.json", ["--test"],
                                  last_k=2)
    with open(results / "episodes.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 10 and {r["mode"] for r in rows} == {"fixed", "learn"}
    assert all(r["sim_return"] for r in rows)
    assert (results / "adapt.png").stat().st_size > 10_000
    assert "| heavy | learn | 1 × 5 |" in (results / "table.md").read_text()
    learn_row = next(r for r in summary["adapt"] if r["mode"] == "learn")
    assert learn_row["first_k"]["n"] == 2 and "diff_last_k" in learn_row
    record = json.loads((results / "summary.json").read_text())
    assert record["bench"] == "adapt" and record["code_version"]
    assert record["command"] == "python -m studies.adapt.run --test"
