"""The chunked Fig. 8 protocol reproduces garbi-train's runs and summarises its chunks."""

import csv
import json

import numpy as np

from garbi_hil.train import runner
from garbi_hil.train.variants import get_variant
from studies.fig8 import sensitivity


def test_chunks_reproduce_the_runner_and_summarise(tmp_path):
    out = tmp_path / "chunks"
    for start, stop in ((0, 2), (2, 3)):
        sensitivity.main(["run", "--setup", "open-choices", "--bearing-fraction", "0.9",
                          "--beta", "0.95", "--runs", str(start), str(stop), "--episodes",
                          "80", "--out", str(out)])
    with np.load(out / "open-choices_bf0.9_b0.95_r000-002.npz") as data:
        theta, final, seeds = data["theta"], data["final_return"], data["seed"]
        meta = json.loads(str(data["meta"]))
    assert meta["params"]["task"]["reset_bearing_fraction"] == 0.9
    v = sensitivity.SETUPS["open-choices"].build(0.9)
    returns, _, _, ref_theta = runner.one_run(runner.run_seed(0, 1), 80, v.params, v.learner,
                                              v.policy)
    assert seeds[1] == runner.run_seed(0, 1)
    assert np.array_equal(theta[1], ref_theta) and final[1] == returns.astype(float).mean()
    sensitivity.main(["summarise", str(out), "--out", str(tmp_path / "s")])
    rows = list(csv.DictReader((tmp_path / "s.csv").open()))
    assert len(rows) == 1 and rows[0]["runs"] == "3" and rows[0]["setup"] == "open-choices"
    assert (tmp_path / "s.md").read_text().count("outside band") == 1


def test_unscaled_setup_only_drops_the_input_scaling():
    scaled = get_variant("open-choices")
    unscaled = sensitivity.SETUPS["open-choices-unscaled"].build(1.0)
    assert unscaled.policy.obs_scale == (1.0, 1.0, 1.0, 1.0)
    assert unscaled.policy.init_scale == scaled.policy.init_scale
    assert unscaled.learner == scaled.learner and unscaled.params == scaled.params
