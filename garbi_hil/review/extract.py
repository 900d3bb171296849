"""``garbi-log extract-policy``: a weight snapshot of a learn-mode dive -> a policy file.

In learn mode the agent logs its weights on ``/agent/weights`` every ``--weights-every``
steps and at each episode end. This writes one of those snapshots as a policy ``.npz``
(``garbi_hil.io.policy_file.save_policy``) that ``load_policy`` and ``garbi-agent --policy``
accept, so a policy learned during a dive can be redeployed.

Which snapshot:

``last``
    the newest snapshot in the log (what the learner ended with, or had when it crashed).
``best``
    the snapshot with the highest *mean return over the next ``window`` episodes*: the
    episodes (ended by success or time-out, not aborted) that started at or after the
    snapshot's step. OLPOMDP changes the weights a little at every step, so those episodes
    were flown with weights close to the snapshot's; the mean over several of them damps
    the luck of single episodes. A snapshot followed by no finished episode cannot be
    judged and is not a candidate, and neither is one followed by fewer than ``window``
    (so that late snapshots do not win on the luck of one or two episodes); in a dive too
    short for that, the window shrinks to the most episodes any snapshot has after it.
    Ties go to the later snapshot. The score, the number of episodes behind it and the
    window are written into the policy's metadata.

The network shape, observation scaling and action table come from the policy metadata the
agent stored in the log (``garbi-agent`` metadata record); the new file names the source
log, the snapshot (step, episode, time) and the code versions of the dive and of this tool.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from garbi_hil.cli_common import CommandError
from garbi_hil.contract import log_topics as topics
from garbi_hil.core import policy as mlp
from garbi_hil.io.policy_file import (
    Policy,
    PolicyFileError,
    check_policy,
    load_policy,
    save_policy,
    validate_metadata,
)
from garbi_hil.review.fields import integer, number, record
from garbi_hil.review.reader import ReviewLog, read_log
from garbi_hil.review.summary import episodes as episode_list

TOPICS = (topics.WEIGHTS, topics.EPISODE)
DEFAULT_WINDOW = 10


class NothingToExtract(CommandError):
    """The log holds no usable weight snapshot: exit code 2."""


@dataclass
class Snapshot:
    index: int
    step: int
    episode: int
    log_time_ns: int
    theta: np.ndarray
    score: float | None = None
    """Mean return of the episodes that follow it (``best``), or None."""
    scored_episodes: int = 0


def snapshots(log: ReviewLog) -> list[Snapshot]:
    out = []
    for i, m in enumerate(log.on(topics.WEIGHTS)):
        d = record(m.data)
        theta = d.get("theta")
        if not isinstance(theta, list) or not theta:
            continue
        values = [number(v) for v in theta]
        if any(v is None for v in values):  # JSON null for a non-finite weight, or junk
            continue
        out.append(Snapshot(i, integer(d.get("step"), -1), integer(d.get("episode"), -1),
                            m.log_time_ns, np.asarray(values, dtype=float)))
    return out


def score(snaps: list[Snapshot], log: ReviewLog, window: int) -> None:
    """Fill ``score``: mean return of the next ``window`` finished episodes."""
    finished = [e for e in episode_list(log)
                if e["outcome"] not in ("aborted", "unfinished") and e["return"] is not None
                and e["start_step"] is not None]
    for s in snaps:
        following = [float(e["return"]) for e in finished if e["start_step"] >= s.step][:window]
        s.scored_episodes = len(following)
        s.score = float(np.mean(following)) if following else None


def policy_template(log: ReviewLog) -> Policy:
    """Shape, scaling and actions of the policy the dive started from, checked as strictly
    as ``load_policy`` checks a file (NothingToExtract if they would not make one)."""
    meta = log.agent_meta_dict("policy_metadata")
    params = log.agent_meta_dict("params")
    # the defaults, as save_policy would write them; then what the log says, key by key
    candidate = check_policy(Policy(theta=np.zeros(mlp.PolicyShape().n_params)))
    candidate.update({k: meta[k] for k in ("network", "observation") if k in meta})
    table = meta["actions"] if "actions" in meta else params.get("actions")
    if table is not None:
        candidate["actions"] = table
    try:
        shape, scale, actions = validate_metadata(candidate, f"{log.path}: policy metadata")
    except PolicyFileError as exc:
        raise NothingToExtract(f"the agent's policy metadata is unusable: {exc}") from exc
    return Policy(theta=np.zeros(shape.n_params), shape=shape, obs_scale=scale,
                  actions=actions)


def _utc(ns: int) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(ns / 1e9)) + \
        f".{(ns % 1_000_000_000) // 1_000_000:03d}Z"


def extract_policy(path: str | os.PathLike, out: str | os.PathLike, which: str = "last",
                   window: int = DEFAULT_WINDOW,
                   log: ReviewLog | None = None) -> dict[str, Any]:
    """Write the chosen snapshot as a policy file; returns what was written (JSON-ready).

    Raises NothingToExtract if the log has no weight snapshots (not a learn-mode dive) or,
    for ``best``, none that is followed by a finished episode."""
    if which not in ("last", "best"):
        raise ValueError(f"which must be 'last' or 'best', not {which!r}")
    path, out = Path(path), Path(out)
    if log is None:
        log = read_log(path, TOPICS)
    snaps = snapshots(log)
    if not snaps:
        learn = log.agent_meta_dict("config").get("learn")
        hint = ("it was not a --learn dive" if learn is False
                else "it is a learn-mode log cut before the first snapshot" if learn
                else "no agent metadata either")
        raise NothingToExtract(f"{path}: no weight snapshots (/agent/weights) in this log: "
                               f"{hint}")
    template = policy_template(log)
    snaps = [s for s in snaps if s.theta.size == template.shape.n_params]
    if not snaps:
        raise NothingToExtract(f"{path}: weight snapshots do not match the network "
                               f"{template.shape} of the log's policy")
    score(snaps, log, window)
    if which == "last":
        chosen = snaps[-1]
    else:
        need = min(window, max(s.scored_episodes for s in snaps))
        judged = [s for s in snaps if s.score is not None and s.scored_episodes >= need]
        if not judged:
            raise NothingToExtract(f"{path}: no snapshot is followed by a finished episode, "
                                   "so none can be judged; use --which last")
        chosen = max(reversed(judged), key=lambda s: s.score)  # ties: the later one
    meta = log.metadata.get("garbi-agent", {})
    config = log.agent_meta_dict("config")
    rep = log.report
    start_ns = rep.start_ns if rep and rep.start_ns is not None else chosen.log_time_ns
    info = {
        "which": which,
        "index": chosen.index,
        "of": len(snaps),
        "step": chosen.step,
        "episode": chosen.episode,
        "log_time_ns": chosen.log_time_ns,
        "time_utc": _utc(chosen.log_time_ns),
        "dive_time_s": round((chosen.log_time_ns - start_ns) / 1e9, 3),
        "score_mean_return_next_episodes": chosen.score,
        "score_episodes": chosen.scored_episodes,
        "score_window": window,
    }
    extra = {
        "origin": f"garbi-log extract-policy --which {which}",
        "source_log": {"path": str(path.resolve()), "name": path.name,
                       "size_bytes": rep.size_bytes if rep else None,
                       "complete": log.complete,
                       "dive_started_utc": meta.get("started_utc")},
        "snapshot": info,
        "learning": {k: config.get(k) for k in ("alpha", "beta", "seed", "from_scratch",
                                                "reset_trace", "entropy") if k in config},
        # Recorded as the policy's training set-up, so that --learn from this file carries
        # on with the learner settings of the dive that produced it.
        "training": {"learner": log.agent_meta("learner", None), "origin": "online dive"},
        "source_policy": {"path": meta.get("policy_path") or None,
                          "sha256": meta.get("policy_sha256") or None},
        "source_code_version": meta.get("code_version"),
        "return_achieved": chosen.score,
    }
    policy = Policy(theta=chosen.theta, shape=template.shape, obs_scale=template.obs_scale,
                    actions=template.actions, metadata={})
    try:
        save_policy(out, policy, extra=extra)
    except PolicyFileError as exc:
        raise NothingToExtract(f"{path}: the chosen snapshot does not make a valid policy "
                               f"({exc})") from exc
    except OSError as exc:
        raise CommandError(f"cannot write {out}: {exc.strerror or exc}") from exc
    try:
        load_policy(out)  # the file must be one that garbi-agent accepts
    except PolicyFileError as exc:  # pragma: no cover - would be a bug in this module
        raise CommandError(f"wrote {out} but it does not load: {exc}", code=1) from exc
    return {"out": str(out), **info}
