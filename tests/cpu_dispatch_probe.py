"""Digests of every computation that must be the same bits on every x86-64 CPU.

Run as a script (``python tests/cpu_dispatch_probe.py``), it prints one JSON object of
sha256 digests: short training runs of the compiled kernel, a frozen evaluation, the pure
core's training reference, the agent's online-learning path (policy forward, gradients,
OLPOMDP update, the timestamped Savitzky-Golay filter) and the camera model. The tests in
``tests/core/test_cross_cpu.py`` run it under each CPU-dispatch setting this machine can vary
(glibc's libm variant, numba's target CPU, NumPy's SIMD paths, OpenBLAS's kernels) and
compare the digests with each other and with the golden ones.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np


def _sha(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def kernel_digests(episodes: int) -> dict[str, str]:
    from garbi_hil.core.params import GarbiParams
    from garbi_hil.core.policy import PolicyConfig
    from garbi_hil.train import runner
    from garbi_hil.train.variants import get_variant
    out = {}
    for name in ("faithful", "entropy"):
        v = get_variant(name)
        out[f"kernel/{name}"] = _sha(*runner.one_run(2024, episodes, v.params, v.learner,
                                                      v.policy))
    theta = np.random.default_rng(3).normal(size=31)
    out["kernel/frozen"] = _sha(*runner.one_run(5, episodes, GarbiParams(), None,
                                                PolicyConfig(), theta=theta))
    return out


def core_digests() -> dict[str, str]:
    from garbi_hil.core import training
    from garbi_hil.core.olpomdp import OlpomdpConfig
    from garbi_hil.core.params import GarbiParams, TaskParams
    from garbi_hil.core.policy import PolicyConfig
    noisy = GarbiParams(task=TaskParams(feature_noise_std=0.02))
    ref = training.train_run(11, 3, noisy, OlpomdpConfig(entropy_weight=1.0), PolicyConfig())
    return {"core/training": _sha(ref.returns, ref.steps, ref.theta)}


def agent_learning_digest() -> dict[str, str]:
    """The agent's per-step learning: forward, sample, gradients, update, as control.py
    does it, on a fixed stream of observations and rewards; and its filter."""
    from garbi_hil.core import olpomdp
    from garbi_hil.core import policy as mlp
    from garbi_hil.core.savgol import StreamingDerivative
    rng = np.random.default_rng(7)
    shape = mlp.PolicyShape()
    config = olpomdp.OlpomdpConfig(alpha=1e-2, entropy_weight=0.5, baseline_rate=0.01)
    state = olpomdp.OlpomdpState.start(mlp.initial_theta(rng, shape, 0.5))
    tracker = StreamingDerivative(5, 2, 0.1)
    tracker.reset(0.0, (0.3, -0.2))
    t, derivs = 0.0, []
    for _ in range(300):
        t += 0.08 + 0.04 * rng.random()
        d = tracker.push(t, (rng.random(), 2.0 * rng.random() - 1.0))
        derivs.append(d)
        obs = np.array([rng.random(), 2.0 * rng.random() - 1.0, d[0], d[1]]) * 3.0
        probs, hidden = mlp.forward(state.theta, obs, shape)
        action = mlp.sample_action(probs, rng.random())
        grad = mlp.grad_log_prob(state.theta, obs, action, shape, probs, hidden)
        grad_h = mlp.grad_entropy(state.theta, obs, shape, probs, hidden)
        state = olpomdp.update(state, grad, -1.0 + 2.0 * rng.random(), config, grad_h)
    return {"agent/learning": _sha(state.theta, state.trace, np.array(derivs))}


def camera_digest() -> dict[str, str]:
    from garbi_hil.core import camera
    from garbi_hil.core.params import GarbiParams
    from garbi_hil.core.vehicle import VehicleState
    p = GarbiParams()
    rng = np.random.default_rng(5)
    rows = []
    for _ in range(2000):
        state = VehicleState(x_m=rng.normal(), y_m=rng.normal(),
                             heading_rad=rng.uniform(-np.pi, np.pi))
        target = (rng.uniform(-5, 5), rng.uniform(-5, 5))
        view = camera.view_target(state, target, p.camera, p.task)
        fwd, stb = camera.target_in_camera_frame(state, target, p.camera)
        u, v, radius = camera.project_to_image(abs(fwd) + 0.2, stb, p.camera, p.task)
        rows.append((view.fx, view.fy, view.distance_m, view.bearing_rad, u, v, radius,
                     *camera.view_from_image(u, radius, p.camera, p.task)))
    return {"core/camera": _sha(np.array(rows))}


def main() -> None:
    import sys
    episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 30
    digests = {}
    digests.update(agent_learning_digest())
    digests.update(camera_digest())
    digests.update(core_digests())
    digests.update(kernel_digests(episodes))
    print(json.dumps(digests, sort_keys=True))


if __name__ == "__main__":
    main()
