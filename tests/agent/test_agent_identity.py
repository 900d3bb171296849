"""The agent's own MAVLink identity (``--sysid``/``--compid``): ArduSub, and the emulator,
act only on MANUAL_CONTROL from SYSID_MYGCS. Against an emulator whose SYSID_MYGCS is 42, an
agent with the default sysid 255 is dropped (and told once by STATUSTEXT), and one started
with ``--sysid 42`` flies. Real processes on 127.0.0.1; the dive log read back with the mcap
library, the emulator's own link counters from its ``--stats-json``."""

from __future__ import annotations

import json

from agent_harness import Link, Processes, run_agent
from mcap.reader import make_reader

from garbi_hil.contract import log_topics as topics


def dive(tmp_path, *agent_args: str) -> tuple[dict, list[str], object]:
    link = Link()
    stats = tmp_path / "emu.json"
    log = tmp_path / "dive.mcap"
    with Processes() as procs:
        procs.emulator(link, "--gcs-sysid", "42", "--stats-json", str(stats),
                       log=tmp_path / "emu.log")
        done = run_agent(link, *agent_args, "--duration", "5", "--log", str(log),
                         "--connect-timeout", "15", timeout=60)
    assert done.returncode == 0, done.stderr + done.stdout
    texts = []
    with open(log, "rb") as f:
        for _s, _c, message in make_reader(f).iter_messages(
                topics=[topics.mavlink_in("STATUSTEXT")]):
            texts.append(json.loads(message.data)["text"])
    return json.loads(stats.read_text()), texts, done


def test_manual_control_from_another_sysid_is_dropped_and_told(tmp_path):
    stats, texts, done = dive(tmp_path)
    assert "as GCS 255/190" in done.stdout
    link = stats["links"][0]
    # every MANUAL_CONTROL (ten a second) was ignored, and the vehicle never moved
    assert link["ignored"] > 30 and link["ignored"] > link["handled"], link
    assert "MANUAL_CONTROL sysid 255 ignored: SYSID_MYGCS=42" in texts, texts


def test_manual_control_is_taken_when_sysid_matches_sysid_mygcs(tmp_path):
    stats, texts, done = dive(tmp_path, "--sysid", "42", "--compid", "191")
    assert "as GCS 42/191" in done.stdout
    link = stats["links"][0]
    assert link["ignored"] == 0 and link["handled"] > 30, link
    assert not any("ignored: SYSID_MYGCS" in t for t in texts), texts


def test_a_mavlink_id_out_of_range_is_a_usage_error(tmp_path):
    link = Link()
    for flag in ("--sysid", "--compid"):
        done = run_agent(link, flag, "0", "--log", str(tmp_path / "d.mcap"), timeout=30)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, done.stderr
        assert f"{flag} must lie in [1, 255]" in lines[0]
