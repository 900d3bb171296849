"""Policy files: size limits checked from the zip directory before anything is read, strict
metadata (types, ranges, finiteness), and the learner checkpoint check that garbi-agent
--resume relies on."""

from __future__ import annotations

import io
import json
import math
import time
import zipfile

import numpy as np
import pytest
from numpy.lib import format as npy_format

from garbi_hil.core import policy as mlp
from garbi_hil.io.policy_file import (
    Policy,
    PolicyFileError,
    load_policy,
    policy_metadata,
    save_policy,
    shipped_policy_path,
    validate_checkpoint_state,
)

SHAPE = mlp.PolicyShape()


def npy(array) -> bytes:
    buf = io.BytesIO()
    npy_format.write_array(buf, np.asarray(array), allow_pickle=False)
    return buf.getvalue()


def layers(n_hidden=3, value=None):
    shape = mlp.PolicyShape(4, n_hidden, 4)
    theta = np.linspace(-1, 1, shape.n_params) if value is None else np.full(shape.n_params,
                                                                            value)
    return mlp.unpack(theta, shape)


def write_npz(path, meta_text, arrays, extra_members=(), compression=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compression=compression) as z:
        z.writestr("metadata.npy", npy(np.array(meta_text)))
        for name, arr in arrays.items():
            z.writestr(f"{name}.npy", npy(arr))
        for name, data in extra_members:
            z.writestr(name, data)
    return path


def good_meta(n_hidden=3):
    meta = policy_metadata(Policy(theta=np.zeros(mlp.PolicyShape(4, n_hidden, 4).n_params),
                                  shape=mlp.PolicyShape(4, n_hidden, 4),
                                  obs_scale=(3.0, 3.0, 1.0, 1.0)))
    return meta


def test_the_helpers_make_a_policy_that_loads(tmp_path):
    path = write_npz(tmp_path / "p.npz", json.dumps(good_meta()), layers())
    assert load_policy(path).obs_scale == (3.0, 3.0, 1.0, 1.0)
    assert load_policy(shipped_policy_path()).shape == SHAPE


@pytest.mark.timeout(30)
def test_a_huge_member_is_refused_from_the_zip_directory(tmp_path):
    """A small zip holding a large member (here 64 MB of zeros in 65 kB; the same as the
    1.6 GB one of the issue, only cheaper to make) is refused before it is decompressed."""
    big = npy(np.zeros(8 * 1024 * 1024))
    path = write_npz(tmp_path / "bomb.npz", json.dumps(good_meta()), layers(),
                     extra_members=[("junk.npy", big)], compression=zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 200_000
    t = time.perf_counter()
    with pytest.raises(PolicyFileError, match="junk.npy.*over the limit"):
        load_policy(path)
    assert time.perf_counter() - t < 0.5


def test_an_npy_header_claiming_a_huge_array_is_refused(tmp_path):
    data = bytearray(npy(np.zeros(12)))  # w1 (3 x 4) float64
    header = bytes(data[:128]).replace(b"(12,)", b"(1099511627776,)")
    header = header.replace(b" " * 11 + b"\n", b"\n")  # same header length
    assert len(header) == 128  # after the magic and version (8 bytes), the header dict:
    assert npy_format.read_array_header_1_0(io.BytesIO(header[8:]))[0] == (2 ** 40,)
    path = tmp_path / "p.npz"
    arrays = layers()
    write_npz(path, json.dumps(good_meta()), {k: v for k, v in arrays.items() if k != "w1"},
              extra_members=[("w1.npy", header + bytes(data[128:]))])
    with pytest.raises(PolicyFileError, match="header .* does not match its 96 bytes"):
        load_policy(path)


def too_many_members(path):
    extra = [(f"x{i}.npy", npy(np.zeros(1))) for i in range(40)]
    return write_npz(path, json.dumps(good_meta()), layers(), extra_members=extra)


def test_other_archive_limits(tmp_path):
    with pytest.raises(PolicyFileError, match="archive members"):
        load_policy(too_many_members(tmp_path / "many.npz"))
    big = tmp_path / "big.npz"
    big.write_bytes(b"PK" + b"\0" * (17 * 1024 * 1024))
    with pytest.raises(PolicyFileError, match="over the limit"):
        load_policy(big)


def set_path(meta, keys, value):
    d = meta
    for k in keys[:-1]:
        d = d[k]
    d[keys[-1]] = value


LAX = {
    "format_version true": (["format_version"], True, 3),
    "format_version 1.0": (["format_version"], 1.0, 3),
    "n_hidden as a string": (["network", "n_hidden"], "3", 3),
    "n_inputs as a float": (["network", "n_inputs"], 4.0, 3),
    "n_hidden 0": (["network", "n_hidden"], 0, 0),
    "n_hidden true": (["network", "n_hidden"], True, 1),
    "n_hidden negative": (["network", "n_hidden"], -2, 3),
    "scale as strings": (["observation", "scale"], ["3", "3", "1", "1"], 3),
    "scale 1e308": (["observation", "scale"], [1e308, 3.0, 1.0, 1.0], 3),
    "scale zero": (["observation", "scale"], [0.0, 3.0, 1.0, 1.0], 3),
    "scale negative": (["observation", "scale"], [-3.0, 3.0, 1.0, 1.0], 3),
    "scale true": (["observation", "scale"], [True, 3.0, 1.0, 1.0], 3),
    "surge as strings": (["actions", "surge"], ["0.5", "0.5", "-0.5", "-0.5"], 3),
    "yaw as bools": (["actions", "yaw"], [True, False, True, False], 3),
    "NaN in the training record": (["training"], {"alpha": math.nan}, 3),
    "infinite return achieved": (["return_achieved"], math.inf, 3),
    "network a list": (["network"], [4, 3, 4], 3),
}


@pytest.mark.parametrize("case", sorted(LAX))
def test_lax_metadata_is_refused(tmp_path, case):
    keys, value, n_hidden = LAX[case]
    meta = good_meta()
    set_path(meta, keys, value)
    path = write_npz(tmp_path / "p.npz", json.dumps(meta), layers(n_hidden))  # NaN -> NaN
    with pytest.raises(PolicyFileError):
        load_policy(path)


def test_numbers_beyond_the_float_range_are_refused(tmp_path):
    text = json.dumps({**good_meta(), "return_achieved": 12345.0}).replace("12345.0", "1e999")
    with pytest.raises(PolicyFileError, match="metadata is not valid JSON"):
        load_policy(write_npz(tmp_path / "a.npz", text, layers()))
    # huge but finite weights are a learner's business (garbi-agent checkpoints them)
    assert load_policy(write_npz(tmp_path / "b.npz", json.dumps(good_meta()),
                                 layers(value=1e300))).theta[0] == 1e300


def test_save_writes_only_files_that_load(tmp_path):
    # non-finite numbers in free-form metadata are written as null ...
    path = save_policy(tmp_path / "p.npz", Policy(theta=np.zeros(SHAPE.n_params)),
                       {"evaluation": {"ci95": [math.nan, math.inf]}})
    assert load_policy(path).metadata["evaluation"] == {"ci95": [None, None]}
    # ... but a policy that would not load is refused, and nothing is written
    for bad in (Policy(theta=np.full(SHAPE.n_params, math.nan)),
                Policy(theta=np.zeros(SHAPE.n_params), obs_scale=(1e308, 1.0, 1.0, 1.0)),
                Policy(theta=np.zeros(SHAPE.n_params + 1))):
        with pytest.raises(PolicyFileError):
            save_policy(tmp_path / "bad.npz", bad)
    assert not (tmp_path / "bad.npz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]


# --- learner checkpoints ---------------------------------------------------------------

def checkpoint(**changes):
    """What garbi-agent's save_checkpoint writes."""
    rng = np.random.default_rng(5)
    rng.random()
    state = {"trace": [0.01 * i for i in range(SHAPE.n_params)], "baseline": -1.5,
             "steps_total": 1200, "episodes": 30, "rng_state": rng.bit_generator.state,
             "learner": {"alpha": 0.001, "beta": 0.9}, "saved_utc": "2025-01-01T00:00:00Z",
             "source_policy_sha256": None, "skipped_updates": 0}
    for key, value in changes.items():
        if value is KeyError:
            state.pop(key)
        else:
            state[key] = value
    return state


def rng_with(**changes):
    state = np.random.default_rng(1).bit_generator.state
    inner = dict(state["state"])
    for key in ("state", "inc"):
        if key in changes:
            inner[key] = changes.pop(key)
    return {**state, "state": inner, **changes}


BAD_CHECKPOINTS = {
    "baseline NaN": dict(baseline=math.nan),
    "baseline inf": dict(baseline=math.inf),
    "baseline -inf": dict(baseline=-math.inf),
    "baseline a string": dict(baseline="-1.5"),
    "baseline true": dict(baseline=True),
    "trace NaN": dict(trace=[math.nan] * SHAPE.n_params),
    "trace inf": dict(trace=[0.0] * (SHAPE.n_params - 1) + [math.inf]),
    "trace strings": dict(trace=["0.1"] * SHAPE.n_params),
    "trace too short": dict(trace=[0.0] * 3),
    "trace missing": dict(trace=KeyError),
    "steps negative": dict(steps_total=-1),
    "steps a float": dict(steps_total=12.0),
    "steps true": dict(steps_total=True),
    "episodes negative": dict(episodes=-3),
    "episodes missing": dict(episodes=KeyError),
    "skipped updates negative": dict(skipped_updates=-1),
    "learner a list": dict(learner=[1, 2]),
    "rng_state missing": dict(rng_state=KeyError),
    "rng_state a string": dict(rng_state="PCG64"),
    "rng_state another generator": dict(rng_state=np.random.MT19937(1).state),
    "rng_state negative state": dict(rng_state=rng_with(state=-1)),
    "rng_state state too big": dict(rng_state=rng_with(state=1 << 130)),
    "rng_state inc a string": dict(rng_state=rng_with(inc="7")),
    "rng_state has_uint32 2": dict(rng_state=rng_with(has_uint32=2)),
    "rng_state missing uinteger": dict(rng_state={k: v for k, v in rng_with().items()
                                                  if k != "uinteger"}),
}


def test_a_checkpoint_as_the_agent_writes_it_passes():
    state = checkpoint()
    assert validate_checkpoint_state(state, SHAPE.n_params) is state
    assert validate_checkpoint_state(checkpoint(baseline=KeyError)) is not None  # optional
    restored = np.random.default_rng()
    restored.bit_generator.state = state["rng_state"]  # what the agent then does


@pytest.mark.parametrize("case", sorted(BAD_CHECKPOINTS))
def test_a_bad_checkpoint_is_refused(case):
    with pytest.raises(PolicyFileError, match="checkpoint"):
        validate_checkpoint_state(checkpoint(**BAD_CHECKPOINTS[case]), SHAPE.n_params)


def test_checkpoints_in_policy_files(tmp_path):
    theta = np.linspace(-1, 1, SHAPE.n_params)
    path = save_policy(tmp_path / "ckpt.npz", Policy(theta=theta), {"checkpoint": checkpoint()})
    assert load_policy(path).metadata["checkpoint"]["steps_total"] == 1200
    with pytest.raises(PolicyFileError, match="baseline"):
        save_policy(tmp_path / "nan.npz", Policy(theta=theta),
                    {"checkpoint": checkpoint(baseline=math.nan)})
    assert not (tmp_path / "nan.npz").exists()
    # a file written by something else with a bad checkpoint does not load
    meta = {**good_meta(), "checkpoint": checkpoint(steps_total=-5)}
    with pytest.raises(PolicyFileError, match="steps_total"):
        load_policy(write_npz(tmp_path / "neg.npz", json.dumps(meta), layers()))
    meta = {**good_meta(), "checkpoint": checkpoint(baseline=math.inf)}
    with pytest.raises(PolicyFileError):  # written as the token Infinity
        load_policy(write_npz(tmp_path / "inf.npz", json.dumps(meta), layers()))
