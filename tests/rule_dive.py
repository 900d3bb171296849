"""The hand-written rule as a policy file, and the exact outcomes of its seeded lockstep
dive, shared by the dive, fault, pilot and BlueOS tests; and a real-time rule dive with a
second MAVLink link on the emulator (pilot and failsafe tests)."""

from __future__ import annotations

import socket
from contextlib import contextmanager
from pathlib import Path

from garbi_hil.contract.episodes import episodes
from garbi_hil.io.policy_file import save_policy
from garbi_hil.train.evaluate import hand_rule_network

RULE_EPISODES = 16


RULE_OUTCOMES = [(-9, 10), (-186, 73), (-9, 10), (-47, 48), (-28, 29), (-12, 13), (-64, 65),
                 (-41, 42), (-185, 72), (-76, 77), (-50, 32), (-11, 12), (-47, 48), (-72, 16),
                 (-14, 15), (-61, 62)]
"""(return, steps) of each seeded lockstep episode with the hand-written rule, all successes:
a lockstep dive is deterministic, so its outcome is exact."""


def outcomes(log) -> list[tuple[int, int]]:
    eps = episodes(log)
    assert all(e.success for e in eps), [e.outcome for e in eps]
    return [(int(e.episode_return), e.steps) for e in eps]


def rule_policy(path: Path) -> Path:
    """docs/task.md's hand-written rule in the 4-3-4 net, as a policy file."""
    return save_policy(path, hand_rule_network(), extra={"origin": "hand-written rule (tests)"})




@contextmanager
def real_time_rule_dive(tmp_path: Path, *agent_args: str):
    """The emulator and the agent (the rule, real time) as processes, with one more emulator
    link (``udpin:``) for a second ground station or a third peer; yields (agent, link,
    that link's port, log path, agent output path) once the agent logs."""
    from agent_harness import Link, Processes, free_port, wait_for  # processes: only here

    link, peer_port = Link(), free_port(socket.SOCK_DGRAM)
    log_path, out = tmp_path / "dive.mcap", tmp_path / "agent.log"
    with Processes() as procs:
        procs.emulator(link, "--seed", "5", "--mavlink", f"udpin:127.0.0.1:{peer_port}",
                       log=tmp_path / "emu.log")
        agent = procs.agent(link, "--policy", str(rule_policy(tmp_path / "p.npz")),
                            "--log", str(log_path), "--clock", "realtime", *agent_args,
                            log=out)
        assert wait_for(lambda: out.exists() and "logging to" in out.read_text(), 40), \
            out.read_text() if out.exists() else "no agent output"
        yield agent, link, peer_port, log_path, out
