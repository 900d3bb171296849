"""Policy network, its analytic gradient, OLPOMDP, and policy files."""

import json
import pickle
import zipfile

import numpy as np
import pytest

from garbi_hil.core import olpomdp
from garbi_hil.core import policy as mlp
from garbi_hil.io.policy_file import Policy, PolicyFileError, load_policy, save_policy

SHAPE = mlp.PolicyShape()


def test_shape_has_31_parameters_and_pack_round_trips():
    assert SHAPE.n_params == 4 * 3 + 3 + 3 * 4 + 4
    theta = np.arange(SHAPE.n_params, dtype=float)
    assert np.array_equal(mlp.pack(mlp.unpack(theta, SHAPE), SHAPE), theta)


def test_forward_is_a_distribution():
    rng = np.random.default_rng(0)
    theta = rng.normal(size=SHAPE.n_params) * 3
    probs, hidden = mlp.forward(theta, np.array([0.3, -0.8, 0.2, 1.5]), SHAPE)
    assert probs.sum() == pytest.approx(1.0) and np.all(probs > 0)
    assert np.all(np.abs(hidden) < 1)


@pytest.mark.parametrize("action", range(4))
def test_grad_log_prob_matches_finite_differences(action):
    rng = np.random.default_rng(action)
    theta = rng.normal(size=SHAPE.n_params)
    obs = rng.normal(size=4)
    analytic = mlp.grad_log_prob(theta, obs, action, SHAPE)
    numeric = np.zeros_like(theta)
    eps = 1e-6
    for i in range(theta.size):
        up, down = theta.copy(), theta.copy()
        up[i] += eps
        down[i] -= eps
        numeric[i] = (np.log(mlp.forward(up, obs, SHAPE)[0][action])
                      - np.log(mlp.forward(down, obs, SHAPE)[0][action])) / (2 * eps)
    assert analytic == pytest.approx(numeric, abs=1e-7)


def test_grad_entropy_matches_finite_differences():
    rng = np.random.default_rng(42)
    theta, obs = rng.normal(size=SHAPE.n_params), rng.normal(size=4)
    analytic = mlp.grad_entropy(theta, obs, SHAPE)
    numeric = np.zeros_like(theta)
    eps = 1e-6
    for i in range(theta.size):
        up, down = theta.copy(), theta.copy()
        up[i] += eps
        down[i] -= eps
        numeric[i] = (mlp.entropy(mlp.forward(up, obs, SHAPE)[0])
                      - mlp.entropy(mlp.forward(down, obs, SHAPE)[0])) / (2 * eps)
    assert analytic == pytest.approx(numeric, abs=1e-7)


def test_sample_action_inverse_cdf():
    probs = np.array([0.1, 0.2, 0.3, 0.4])
    assert [mlp.sample_action(probs, u) for u in (0.0, 0.099, 0.1, 0.35, 0.61, 0.999)] == \
        [0, 0, 1, 2, 3, 3]
    assert mlp.greedy_action(probs) == 3


def test_olpomdp_update_matches_algorithm_1_by_hand():
    cfg = olpomdp.OlpomdpConfig(alpha=0.5, beta=0.9)
    state = olpomdp.OlpomdpState(theta=np.array([1.0, -2.0]), trace=np.array([0.2, 0.4]))
    new = olpomdp.update(state, np.array([1.0, -1.0]), reward=-20.0, config=cfg)
    # z = 0.9 * [0.2, 0.4] + [1, -1] = [1.18, -0.64]; theta += 0.5 * -20 * z
    assert new.trace == pytest.approx([1.18, -0.64])
    assert new.theta == pytest.approx([1.0 - 11.8, -2.0 + 6.4])
    assert state.theta == pytest.approx([1.0, -2.0])  # pure: input untouched


def test_olpomdp_trace_reset_and_baseline_options():
    state = olpomdp.OlpomdpState(theta=np.zeros(2), trace=np.ones(2), baseline=-1.0)
    kept = olpomdp.begin_episode(state, olpomdp.OlpomdpConfig())
    assert np.array_equal(kept.trace, np.ones(2))
    cleared = olpomdp.begin_episode(state, olpomdp.OlpomdpConfig(reset_trace_each_episode=True))
    assert np.array_equal(cleared.trace, np.zeros(2))
    cfg = olpomdp.OlpomdpConfig(alpha=1.0, beta=0.0, baseline_rate=0.5)
    new = olpomdp.update(state, np.array([1.0, 2.0]), reward=-3.0, config=cfg)
    assert new.theta == pytest.approx([-2.0, -4.0])  # (r - b) = -2
    assert new.baseline == pytest.approx(-2.0)


@pytest.mark.parametrize("bad", [dict(alpha=0.0), dict(alpha=float("nan")), dict(beta=1.0),
                                 dict(beta=-0.1), dict(baseline_rate=1.0)])
def test_olpomdp_config_rejects_bad_values(bad):
    with pytest.raises(ValueError):
        olpomdp.OlpomdpConfig(**bad)


# --- policy files ----------------------------------------------------------------------

def good_policy():
    return Policy(theta=np.linspace(-1, 1, SHAPE.n_params), obs_scale=(2.0, 1.0, 1.0, 0.5))


def test_policy_file_round_trip(tmp_path):
    path = save_policy(tmp_path / "p.npz", good_policy(), {"training": {"seed": 7}})
    loaded = load_policy(path)
    assert np.array_equal(loaded.theta, good_policy().theta)
    assert loaded.obs_scale == (2.0, 1.0, 1.0, 0.5)
    assert loaded.metadata["training"] == {"seed": 7}
    assert loaded.metadata["code_version"]
    assert loaded.probabilities([0.3, 0.0, 0.0, 0.0]) == pytest.approx(
        good_policy().probabilities([0.3, 0.0, 0.0, 0.0]))
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write leaves no temp file


def rewrite(path, mutate):
    with np.load(path) as archive:
        arrays = {k: archive[k] for k in archive.files}
    meta = json.loads(str(arrays["metadata"][()]))
    mutate(arrays, meta)
    arrays["metadata"] = np.array(json.dumps(meta))
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


def set_key(d, keys, value):
    for k in keys[:-1]:
        d = d[k]
    d[keys[-1]] = value


CORRUPTIONS = {
    "wrong shape": lambda a, m: a.__setitem__("w1", np.zeros((4, 3))),
    "nan weights": lambda a, m: a["b2"].__setitem__(1, np.nan),
    "inf weights": lambda a, m: a["w2"].__setitem__((0, 0), np.inf),
    "missing array": lambda a, m: a.pop("b1"),
    "missing metadata field": lambda a, m: m.pop("network"),
    "shape mismatch in metadata": lambda a, m: set_key(m, ["network", "n_hidden"], 5),
    "wrong format": lambda a, m: m.__setitem__("format", "something-else"),
    "future version": lambda a, m: m.__setitem__("format_version", 99),
    "wrong activation": lambda a, m: set_key(m, ["network", "hidden_activation"], "relu"),
    "action table mismatch": lambda a, m: set_key(m, ["actions", "surge"], [0.5, 0.5]),
    "observation mismatch": lambda a, m: set_key(m, ["observation", "names"], ["a", "b"]),
    "integer weights": lambda a, m: a.__setitem__("b2", np.zeros(4, dtype=np.int64)),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_load_policy_rejects_corruption(tmp_path, name):
    path = save_policy(tmp_path / "p.npz", good_policy())
    rewrite(path, CORRUPTIONS[name])
    with pytest.raises(PolicyFileError):
        load_policy(path)


def test_load_policy_rejects_missing_metadata(tmp_path):
    path = tmp_path / "p.npz"
    np.savez(path, **mlp.unpack(good_policy().theta, SHAPE))
    with pytest.raises(PolicyFileError, match="metadata"):
        load_policy(path)


def test_load_policy_rejects_pickles(tmp_path):
    path = tmp_path / "p.npz"
    np.savez(path, metadata=np.array([{"evil": 1}], dtype=object),
             **mlp.unpack(good_policy().theta, SHAPE))
    with pytest.raises(PolicyFileError, match="pickle"):
        load_policy(path)
    raw = tmp_path / "raw.npz"
    raw.write_bytes(pickle.dumps({"theta": good_policy().theta}))
    with pytest.raises(PolicyFileError):
        load_policy(raw)


def test_load_policy_rejects_missing_truncated_and_garbage_files(tmp_path):
    with pytest.raises(PolicyFileError, match="not found"):
        load_policy(tmp_path / "nope.npz")
    path = save_policy(tmp_path / "p.npz", good_policy())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(PolicyFileError):
        load_policy(path)
    path.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(PolicyFileError):
        load_policy(path)
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("metadata.npy", b"not an npy")
    with pytest.raises(PolicyFileError):
        load_policy(path)
