"""Zenoh flags and mutual TLS on loopback.

The agent listens on ``tls/127.0.0.1:PORT`` with mutual TLS set up in a Zenoh config file
(``-c``), as docs/interfaces.md describes. A peer holding a certificate from the test CA
delivers camera frames to it; a peer with a certificate from another CA, or none, cannot.
Certificates are made by the test with ``cryptography``. No MAVLink vehicle is started, so
the agent ends with exit code 3 and names what was missing: the camera frames only when
they did not arrive."""

from __future__ import annotations

import json
import time

import pytest
import zenoh
from agent_harness import Link, Processes
from agent_peers import GOOD_JPEG
from tls_pki import make_ca, make_leaf, tls_block

from garbi_hil.agent.cli import parse_config
from garbi_hil.agent.link import zenoh_config
from garbi_hil.contract import log_topics as topics
from garbi_hil.contract.messages import FrameAttachment
from garbi_hil.contract.zenoh_keys import VehicleKeys
from garbi_hil.review.reader import read_dive_log
from garbi_hil.rig.loopback import free_port

KEYS = VehicleKeys()


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca = make_ca(d / "ca", "garbi test CA")
    rogue = make_ca(d / "rogue_ca", "someone else")
    make_leaf(d / "agent", ca)
    make_leaf(d / "peer", ca)
    make_leaf(d / "rogue", rogue)
    return d


def publisher(endpoint: str, tls: dict):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def agent_with_tls(tmp_path, pki, peer_ca: str, peer_me: str | None):
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    config = tmp_path / "agent.json5"
    config.write_text(json.dumps({  # JSON is JSON5
        "mode": "peer", "listen": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_block(pki, "ca", "agent", listen=True)}}}))
    link = Link()
    out = tmp_path / "agent.log"
    with Processes() as procs, publisher(endpoint, tls_block(pki, peer_ca, peer_me,
                                                             listen=False)) as z:
        agent = procs.start(["-m", "garbi_hil.agent.cli", "--link",
                             f"udp:127.0.0.1:{link.udp}", "-c", str(config),
                             "--connect-timeout", "3", "--log", str(tmp_path / "t.mcap")],
                            out)
        seq = 0
        while agent.poll() is None and seq < 400:
            meta = FrameAttachment(seq, 0.08 * seq, time.time_ns(), 0, 320, 240)
            z.put(KEYS.image, GOOD_JPEG, attachment=meta.to_bytes())
            seq += 1
            time.sleep(0.02)
        code = agent.wait(20)
    # a start that hears nothing at all leaves no dive log
    log_path = tmp_path / "t.mcap"
    return code, out.read_text(), read_dive_log(log_path) if log_path.exists() else None


@pytest.mark.timeout(60)
def test_peer_with_a_certificate_from_the_ca_delivers_frames(tmp_path, pki):
    code, text, log = agent_with_tls(tmp_path, pki, "ca", "peer")
    assert code == 3 and "MAVLink heartbeat" in text  # no vehicle: expected
    assert "camera frame" not in text, text
    assert len(log.data(topics.CAMERA_IMAGE)) > 10


@pytest.mark.timeout(60)
@pytest.mark.parametrize("ca, me", [("rogue_ca", "rogue"), ("ca", "rogue"), ("ca", None)])
def test_peer_without_a_valid_certificate_cannot_publish(tmp_path, pki, ca, me):
    code, text, log = agent_with_tls(tmp_path, pki, ca, me)
    assert code == 3 and "camera frame" in text, text
    assert log is None  # not one frame (nor anything else) came through


def test_zenoh_flags():
    def conf(*argv):
        c, where = zenoh_config(parse_config(list(argv)))
        return (json.loads(c.get_json("mode")), json.loads(c.get_json("connect/endpoints")),
                json.loads(c.get_json("listen/endpoints")), where)

    mode, connect, _, where = conf()
    assert (mode, connect) == ("peer", ["tcp/127.0.0.1:7447"])
    assert conf("--zenoh", "tcp/127.0.0.1:1")[1] == ["tcp/127.0.0.1:1"]  # the old flag
    mode, connect, listen, where = conf("-m", "client", "-e", "tcp/127.0.0.1:2",
                                        "--zenoh-connect", "tcp/127.0.0.1:3",
                                        "-l", "tcp/127.0.0.1:4")
    assert mode == "client" and connect == ["tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]
    assert listen == ["tcp/127.0.0.1:4"] and "listening on tcp/127.0.0.1:4" in where
    # only listening: nothing to connect to
    assert conf("-l", "tcp/127.0.0.1:5")[1] == []
    c, _ = zenoh_config(parse_config(["--zenoh-cfg", "transport/link/tx/lease:20000"]))
    assert json.loads(c.get_json("transport/link/tx/lease")) == 20000


def test_zenoh_config_file_is_the_base(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:9"]}, '
                    "scouting: {multicast: {enabled: false}}}")
    c, where = zenoh_config(parse_config(["-c", str(path)]))
    assert json.loads(c.get_json("mode")) == "client"
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]
    assert str(path) in where
    c, _ = zenoh_config(parse_config(["-c", str(path), "-m", "peer"]))
    assert json.loads(c.get_json("mode")) == "peer"


@pytest.mark.parametrize("argv", [["-c", "/nonexistent.json5"], ["--zenoh-cfg", "novalue"],
                                  ["--zenoh-cfg", "mode:not json5 ["]])
def test_bad_zenoh_configuration_is_one_line_exit_2(tmp_path, capsys, argv):
    from garbi_hil.agent.cli import main

    code = main([*argv, "--log", str(tmp_path / "x.mcap"), "--connect-timeout", "1"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
