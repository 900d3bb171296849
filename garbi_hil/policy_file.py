"""Policy files: ``.npz`` with the weight arrays and one JSON metadata string, no pickle.

Like a stable-baselines3 archive, the file carries what is needed to run and to trust it:
format version, network shape and activations, the observation spec with its scaling, the
action table, the training configuration and seed, the return achieved and the code
version. ``load_policy`` checks all of it and raises ``PolicyFileError`` on anything off.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from garbi_hil.core import policy as mlp
from garbi_hil.core.params import ActionTable
from garbi_hil.provenance import code_version

FORMAT_NAME = "garbi-hil-policy"
FORMAT_VERSION = 1
OBSERVATION_NAMES = ("f_x", "f_y", "df_x/dt", "df_y/dt")
LAYERS = ("w1", "b1", "w2", "b2")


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


def save_policy(path: str | os.PathLike, policy: Policy,
                extra: dict[str, Any] | None = None) -> Path:
    """Write atomically (temp file + rename), so a crash never leaves half a policy."""
    path = Path(path)
    meta = policy_metadata(policy, extra)
    layers = mlp.unpack(np.asarray(policy.theta, dtype=float), policy.shape)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(handle, metadata=np.array(json.dumps(meta, sort_keys=True)),
                     **{name: np.ascontiguousarray(arr) for name, arr in layers.items()})
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise PolicyFileError(message)


def load_policy(path: str | os.PathLike) -> Policy:
    path = Path(path)
    _require(path.is_file(), f"policy file not found: {path}")
    try:
        archive = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise PolicyFileError(
            f"{path}: not a plain .npz policy (pickled data refused): {exc}") from exc
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise PolicyFileError(f"{path}: unreadable policy file ({exc})") from exc
    with archive:
        try:
            names = set(archive.files)
            _require("metadata" in names, f"{path}: no metadata record")
            arrays = {name: archive[name] for name in names}
        except ValueError as exc:
            raise PolicyFileError(f"{path}: pickled arrays refused ({exc})") from exc
        except (OSError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise PolicyFileError(f"{path}: corrupt policy file ({exc})") from exc
    try:
        meta = json.loads(str(arrays["metadata"][()]))
    except (json.JSONDecodeError, TypeError, IndexError) as exc:
        raise PolicyFileError(f"{path}: metadata is not JSON ({exc})") from exc
    _require(isinstance(meta, dict), f"{path}: metadata is not a JSON object")
    _require(meta.get("format") == FORMAT_NAME, f"{path}: not a {FORMAT_NAME} file")
    _require(meta.get("format_version") == FORMAT_VERSION,
             f"{path}: format version {meta.get('format_version')!r}, this build reads "
             f"{FORMAT_VERSION}")
    try:
        net = meta["network"]
        shape = mlp.PolicyShape(int(net["n_inputs"]), int(net["n_hidden"]), int(net["n_outputs"]))
        activations = (net["hidden_activation"], net["output_activation"],
                       net["action_distribution"])
        obs_scale = tuple(float(v) for v in meta["observation"]["scale"])
        obs_names = tuple(meta["observation"]["names"])
        actions = ActionTable(tuple(float(v) for v in meta["actions"]["surge"]),
                              tuple(float(v) for v in meta["actions"]["yaw"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise PolicyFileError(f"{path}: incomplete or invalid metadata ({exc!r})") from exc
    _require(activations == ("tanh", "linear", "softmax"),
             f"{path}: unsupported activations {activations}")
    _require(obs_names == OBSERVATION_NAMES and len(obs_scale) == shape.n_inputs,
             f"{path}: observation spec {obs_names} does not match {OBSERVATION_NAMES}")
    _require(all(np.isfinite(obs_scale)), f"{path}: observation scale is not finite")
    _require(actions.n_actions == shape.n_outputs,
             f"{path}: {actions.n_actions} actions for {shape.n_outputs} network outputs")
    layers = {}
    for name, (_, dims) in shape.slices().items():
        _require(name in arrays, f"{path}: missing weight array {name!r}")
        arr = arrays[name]
        _require(arr.shape == dims, f"{path}: {name} has shape {arr.shape}, metadata says {dims}")
        _require(np.issubdtype(arr.dtype, np.floating), f"{path}: {name} is not floating point")
        _require(bool(np.all(np.isfinite(arr))), f"{path}: {name} holds NaN or infinite weights")
        layers[name] = arr
    theta = mlp.pack(layers, shape)
    return Policy(theta=theta, shape=shape, obs_scale=obs_scale, actions=actions, metadata=meta)


def shipped_policy_path(name: str = "garbi_target_reaching.npz") -> Path:
    """The policy shipped with the package (wheel) or the checkout's ``policies/``."""
    installed = Path(__file__).resolve().parent / "_shipped_policies" / name
    if installed.is_file():
        return installed
    return Path(__file__).resolve().parent.parent / "policies" / name
