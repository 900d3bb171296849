"""Policy files: ``.npz`` with the weight arrays and one JSON metadata string, no pickle.

Like a stable-baselines3 archive, the file carries what is needed to run and to trust it:
format version, network shape and activations, the observation spec with its scaling, the
action table, the training configuration and seed, the return achieved and the code
version. ``load_policy`` checks all of it and raises ``PolicyFileError`` on anything off:

* the archive: at most ``MAX_FILE_BYTES``, members at most ``MAX_MEMBER_BYTES`` each
  (read from the zip directory before anything is decompressed), ``.npy`` headers checked
  before an array is allocated, no pickled objects;
* the metadata: strict JSON (NaN, Infinity and out-of-range numbers refused) and strict
  types (a bool is not an integer, a string is not a number), ranges checked
  (``validate_metadata``); a learner ``checkpoint`` record is checked too
  (``validate_checkpoint_state``);
* the weights: shapes as the metadata says, floating point, finite.

``save_policy`` writes only files that pass these checks, atomically.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib import format as npy_format

from garbi_hil.cli_common import atomic_save
from garbi_hil.contract.log_topics import finite
from garbi_hil.core import policy as mlp
from garbi_hil.core.params import ActionTable
from garbi_hil.provenance import code_version

FORMAT_NAME = "garbi-hil-policy"
FORMAT_VERSION = 1
OBSERVATION_NAMES = ("f_x", "f_y", "df_x/dt", "df_y/dt")
LAYERS = ("w1", "b1", "w2", "b2")

# Limits: the real files are a few kB (31 weights and some JSON). A file beyond them is
# refused before anything is decompressed or allocated.
MAX_FILE_BYTES = 16 * 1024 * 1024
"""Largest policy file, and largest sum of its members uncompressed."""
MAX_MEMBER_BYTES = 4 * 1024 * 1024
"""Largest archive member uncompressed (from the zip directory, checked before reading)."""
MAX_MEMBERS = 32
MAX_HIDDEN = 1024
MAX_ACTIONS = 64
MAX_OBS_SCALE = 1e4
"""Observation scales are in (0, MAX_OBS_SCALE] (the shipped policy uses 3 and 1)."""


class PolicyFileError(Exception):
    """A policy file that cannot be used; the message says why in one line."""


@dataclass(frozen=True)
class Policy:
    """A deployable policy: weights plus everything needed to feed and read the network."""

    theta: np.ndarray
    shape: mlp.PolicyShape = field(default_factory=mlp.PolicyShape)
    obs_scale: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    actions: ActionTable = field(default_factory=ActionTable)
    metadata: dict[str, Any] = field(default_factory=dict)

    def probabilities(self, raw_observation) -> np.ndarray:
        obs = np.asarray(raw_observation, dtype=float) * np.asarray(self.obs_scale)
        return mlp.forward(self.theta, obs, self.shape)[0]

    def act(self, raw_observation, uniform: float, greedy: bool = False) -> tuple[int, np.ndarray]:
        probs = self.probabilities(raw_observation)
        action = mlp.greedy_action(probs) if greedy else mlp.sample_action(probs, uniform)
        return action, probs


def policy_metadata(policy: Policy, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "network": {
            "n_inputs": policy.shape.n_inputs,
            "n_hidden": policy.shape.n_hidden,
            "n_outputs": policy.shape.n_outputs,
            "hidden_activation": "tanh",
            "output_activation": "linear",
            "action_distribution": "softmax",
        },
        "observation": {"names": list(OBSERVATION_NAMES), "scale": list(policy.obs_scale)},
        "actions": {"surge": list(policy.actions.surge), "yaw": list(policy.actions.yaw)},
        "code_version": code_version(),
    }
    meta.update({k: v for k, v in policy.metadata.items() if k not in meta})
    if extra:
        meta.update(extra)
    return meta


def check_policy(policy: Policy, extra: dict[str, Any] | None = None,
                 where: str = "policy") -> dict[str, Any]:
    """The metadata ``save_policy`` would write, after checking that the file would load:
    PolicyFileError otherwise (the same checks as ``load_policy``)."""
    meta = policy_metadata(policy, extra)
    shape, _, _ = validate_metadata(meta, where)
    _require(shape == policy.shape, f"{where}: metadata network {shape} is not the "
                                    f"policy's {policy.shape}")
    theta = np.asarray(policy.theta)
    _require(theta.shape == (shape.n_params,) and np.issubdtype(theta.dtype, np.floating),
             f"{where}: {shape.n_params} floating-point weights expected, got "
             f"{theta.dtype} {theta.shape}")
    _check_weights(theta, "weights", where)
    if "checkpoint" in meta:
        validate_checkpoint_state(meta["checkpoint"], shape.n_params, where)
    return meta


def save_policy(path: str | os.PathLike, policy: Policy,
                extra: dict[str, Any] | None = None) -> Path:
    """Write a policy file atomically (``cli_common.atomic_save``: temp file, fsync,
    rename), so a crash never leaves half a policy and a FIFO or device node at ``path`` is
    refused (UnsafeSaveTarget, an OSError), never replaced. PolicyFileError if the policy
    would not load (non-finite or out-of-range values, a bad ``checkpoint`` state);
    non-finite numbers elsewhere in the metadata are written as null."""
    path = Path(path)
    meta = check_policy(policy, extra, str(path))
    text = json.dumps(finite(meta), sort_keys=True, allow_nan=False)
    layers = mlp.unpack(np.asarray(policy.theta, dtype=float), policy.shape)
    with atomic_save(path) as handle:
        np.savez(handle, metadata=np.array(text),
                 **{name: np.ascontiguousarray(arr) for name, arr in layers.items()})
    return path


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise PolicyFileError(message)


# --- reading: the archive ------------------------------------------------------------------

def _npy(data: bytes, name: str, where: str) -> np.ndarray:
    """One ``.npy`` member, its header checked before any array is allocated."""
    buf = io.BytesIO(data)
    try:
        version = npy_format.read_magic(buf)
        if version == (1, 0):
            shape, _fortran, dtype = npy_format.read_array_header_1_0(buf)
        elif version == (2, 0):
            shape, _fortran, dtype = npy_format.read_array_header_2_0(buf)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as exc:  # numpy raises ValueError, SyntaxError... on a bad header
        raise PolicyFileError(f"{where}: {name} is not a valid .npy array "
                              f"({type(exc).__name__}: {exc})") from exc
    if dtype.hasobject:
        raise PolicyFileError(f"{where}: {name} holds Python objects (pickled data refused)")
    count = math.prod(shape)
    _require(count <= MAX_MEMBER_BYTES and count * dtype.itemsize == len(data) - buf.tell(),
             f"{where}: {name}: the .npy header ({shape}, {dtype}) does not match its "
             f"{len(data) - buf.tell():,} bytes of data")
    buf.seek(0)
    try:
        return npy_format.read_array(buf, allow_pickle=False)
    except Exception as exc:  # pragma: no cover - the header was checked
        raise PolicyFileError(f"{where}: {name} does not read ({exc})") from exc


def _read_members(path: Path) -> dict[str, np.ndarray]:
    """The metadata and weight arrays of a policy archive, sizes checked first."""
    size = path.stat().st_size
    _require(size <= MAX_FILE_BYTES, f"{path}: {size:,} bytes, over the limit of "
                                     f"{MAX_FILE_BYTES:,} for a policy file (they are a few kB)")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as exc:
        raise PolicyFileError(f"{path}: unreadable policy file, not an .npz archive "
                              f"({exc})") from exc
    with archive:
        infos = archive.infolist()
        _require(len(infos) <= MAX_MEMBERS,
                 f"{path}: {len(infos)} archive members, a policy has {len(LAYERS) + 1}")
        names = [i.filename for i in infos]
        _require(len(set(names)) == len(names), f"{path}: duplicate archive members")
        total = 0
        for info in infos:
            _require(info.file_size <= MAX_MEMBER_BYTES,
                     f"{path}: member {info.filename[:60]!r} is {info.file_size:,} bytes "
                     f"uncompressed, over the limit of {MAX_MEMBER_BYTES:,}")
            total += info.file_size
        _require(total <= MAX_FILE_BYTES, f"{path}: {total:,} bytes uncompressed, over the "
                                          f"limit of {MAX_FILE_BYTES:,}")
        by_name = {i.filename: i for i in infos}
        if "metadata.npy" not in by_name and {"w.npy", "meta.npy"} <= set(by_name):
            raise PolicyFileError(
                f"{path}: a SARSA Q-table (garbi-train --learner sarsa writes q.npz), not a "
                "policy: garbi-agent and garbi-eval fly policy files (policy.npz from "
                "garbi-train --learner olpomdp or actor-critic)")
        _require("metadata.npy" in by_name, f"{path}: no metadata record")
        arrays = {}
        for name in ("metadata", *LAYERS):
            info = by_name.get(f"{name}.npy")
            if info is None:
                continue  # a missing weight array is reported with the others
            try:
                data = archive.read(info)
            except (zipfile.BadZipFile, OSError, EOFError, ValueError, RuntimeError,
                    NotImplementedError, zlib.error) as exc:
                raise PolicyFileError(f"{path}: corrupt policy file ({name}: {exc})") from exc
            arrays[name] = _npy(data, name, str(path))
    return arrays


def _not_a_json_number(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{text} is out of range")
    return value


def parse_metadata(text: str, where: str = "policy") -> dict[str, Any]:
    """Strict JSON: NaN, Infinity and numbers beyond the float range are refused."""
    try:
        meta = json.loads(text, parse_constant=_not_a_json_number, parse_float=_finite_float)
    except (ValueError, RecursionError) as exc:
        raise PolicyFileError(f"{where}: metadata is not valid JSON ({exc})") from exc
    _require(isinstance(meta, dict), f"{where}: metadata is not a JSON object")
    return meta


# --- reading: the metadata -----------------------------------------------------------------

def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


def _object(parent: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = parent.get(key)
    _require(isinstance(value, dict), f"{where}: metadata {key!r} missing or not an object")
    return value


def _int_in(parent: dict[str, Any], key: str, low: int, high: int, where: str) -> int:
    value = parent.get(key)
    _require(_is_int(value) and low <= value <= high,
             f"{where}: {key} must be an integer in [{low}, {high}], got {value!r}")
    return value


def _numbers(value: Any, what: str, where: str, low: float, high: float,
             length: int | None = None, open_low: bool = False) -> tuple[float, ...]:
    _require(isinstance(value, list) and value and (length is None or len(value) == length),
             f"{where}: {what} must be a list of {length or 'some'} numbers, got "
             f"{repr(value)[:60]}")
    for v in value:
        _require(_is_number(v), f"{where}: {what} holds {v!r}, not a finite number")
        _require((low < v if open_low else low <= v) and v <= high,
                 f"{where}: {what} holds {v!r}, outside {'(' if open_low else '['}{low:g}, "
                 f"{high:g}]")
    return tuple(float(v) for v in value)


def validate_metadata(meta: Any, where: str = "policy"
                      ) -> tuple[mlp.PolicyShape, tuple[float, ...], ActionTable]:
    """Check a policy's metadata strictly (types, ranges, finiteness; a bool is not an
    integer, a string is not a number); returns the network shape, observation scale and
    action table. PolicyFileError on anything off."""
    _require(isinstance(meta, dict), f"{where}: metadata is not a JSON object")
    _require(meta.get("format") == FORMAT_NAME, f"{where}: not a {FORMAT_NAME} file")
    version = meta.get("format_version")
    _require(_is_int(version) and version == FORMAT_VERSION,
             f"{where}: format version {version!r}, this build reads {FORMAT_VERSION}")
    net = _object(meta, "network", where)
    shape = mlp.PolicyShape(
        _int_in(net, "n_inputs", len(OBSERVATION_NAMES), len(OBSERVATION_NAMES), where),
        _int_in(net, "n_hidden", 1, MAX_HIDDEN, where),
        _int_in(net, "n_outputs", 1, MAX_ACTIONS, where))
    activations = tuple(net.get(k) for k in ("hidden_activation", "output_activation",
                                             "action_distribution"))
    _require(activations == ("tanh", "linear", "softmax"),
             f"{where}: unsupported activations {activations}")
    observation = _object(meta, "observation", where)
    names = observation.get("names")
    _require(isinstance(names, list) and tuple(names) == OBSERVATION_NAMES,
             f"{where}: observation spec {repr(names)[:80]} does not match {OBSERVATION_NAMES}")
    obs_scale = _numbers(observation.get("scale"), "observation scale", where, 0.0,
                         MAX_OBS_SCALE, shape.n_inputs, open_low=True)
    table = _object(meta, "actions", where)
    surge = _numbers(table.get("surge"), "actions surge", where, -1.0, 1.0)
    yaw = _numbers(table.get("yaw"), "actions yaw", where, -1.0, 1.0, len(surge))
    _require(len(surge) == shape.n_outputs,
             f"{where}: {len(surge)} actions for {shape.n_outputs} network outputs")
    return shape, obs_scale, ActionTable(surge, yaw)


def _check_weights(arr: np.ndarray, name: str, where: str) -> None:
    # Only finiteness: a learner with a huge step size makes huge but finite weights, and
    # garbi-agent checkpoints them as they are.
    _require(bool(np.all(np.isfinite(arr))), f"{where}: {name} holds NaN or infinite weights")


def validate_checkpoint_state(state: Any, n_params: int | None = None,
                              where: str = "checkpoint") -> dict[str, Any]:
    """Check a learner checkpoint (the ``checkpoint`` record garbi-agent --checkpoint
    writes into a policy file) before resuming from it: ``trace`` a list of finite numbers
    (``n_params`` of them if given), ``baseline`` (optional) a finite number, ``steps_total``
    and ``episodes`` non-negative integers, ``rng_state`` a numpy PCG64 state, and the
    optional ``skipped_updates`` (non-negative integer) and ``learner`` (object). Returns
    ``state``; PolicyFileError on anything off."""
    _require(isinstance(state, dict), f"{where}: checkpoint is not a JSON object")
    trace = state.get("trace")
    _require(isinstance(trace, list) and (n_params is None or len(trace) == n_params),
             f"{where}: checkpoint trace must be a list of "
             f"{n_params if n_params is not None else 'the'} numbers")
    _require(all(_is_number(v) for v in trace),
             f"{where}: checkpoint trace holds NaN, infinite or non-numeric values")
    if "baseline" in state:
        _require(_is_number(state["baseline"]),
                 f"{where}: checkpoint baseline {state['baseline']!r} is not a finite number")
    for key in ("steps_total", "episodes"):
        value = state.get(key)
        _require(_is_int(value) and value >= 0,
                 f"{where}: checkpoint {key} must be a non-negative integer, got {value!r}")
    if "skipped_updates" in state:
        value = state["skipped_updates"]
        _require(_is_int(value) and value >= 0,
                 f"{where}: checkpoint skipped_updates must be a non-negative integer, "
                 f"got {value!r}")
    if "learner" in state:
        _require(isinstance(state["learner"], dict),
                 f"{where}: checkpoint learner settings are not an object")
    rng = state.get("rng_state")
    _require(isinstance(rng, dict) and rng.get("bit_generator") == "PCG64",
             f"{where}: checkpoint rng_state is not a numpy PCG64 state")
    inner = rng.get("state")
    _require(isinstance(inner, dict)
             and all(_is_int(inner.get(k)) and 0 <= inner[k] < 1 << 128
                     for k in ("state", "inc"))
             and rng.get("has_uint32") in (0, 1) and _is_int(rng.get("has_uint32"))
             and _is_int(rng.get("uinteger")) and 0 <= rng["uinteger"] < 1 << 32,
             f"{where}: checkpoint rng_state is malformed")
    try:
        np.random.PCG64().state = rng
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        raise PolicyFileError(f"{where}: checkpoint rng_state is malformed ({exc})") from exc
    return state


def load_policy(path: str | os.PathLike) -> Policy:
    """Read and check a policy file; PolicyFileError with a one-line reason if it is not
    one that can be flown (see ``validate_metadata`` and the size limits)."""
    path = Path(path)
    _require(path.exists(), f"policy file not found: {path}")
    _require(path.is_file(), f"{path}: not a regular file, not a policy")
    try:
        arrays = _read_members(path)
    except OSError as exc:
        raise PolicyFileError(f"{path}: unreadable policy file ({exc})") from exc
    text = arrays["metadata"]
    _require(text.dtype.kind == "U" and text.shape == (),
             f"{path}: metadata is not a JSON string")
    meta = parse_metadata(str(text[()]), str(path))
    shape, obs_scale, actions = validate_metadata(meta, str(path))
    layers = {}
    for name, (_, dims) in shape.slices().items():
        _require(name in arrays, f"{path}: missing weight array {name!r}")
        arr = arrays[name]
        _require(arr.shape == dims, f"{path}: {name} has shape {arr.shape}, metadata says {dims}")
        _require(np.issubdtype(arr.dtype, np.floating), f"{path}: {name} is not floating point")
        _check_weights(arr, name, str(path))
        layers[name] = arr
    theta = mlp.pack(layers, shape)
    if "checkpoint" in meta:
        validate_checkpoint_state(meta["checkpoint"], shape.n_params, str(path))
    return Policy(theta=theta, shape=shape, obs_scale=obs_scale, actions=actions, metadata=meta)


def shipped_policy_path(name: str = "garbi_target_reaching.npz") -> Path:
    """The policy shipped with the package (wheel) or the checkout's ``policies/``."""
    installed = Path(__file__).resolve().parent / "_shipped_policies" / name
    if installed.is_file():
        return installed
    return Path(__file__).resolve().parent.parent / "policies" / name
