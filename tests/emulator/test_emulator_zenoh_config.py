"""``garbi-emulator -c/--config FILE``: a Zenoh JSON5 configuration, as zenoh-python's
examples take it; the command-line flags override it. With a mutual-TLS listener only a
peer holding a certificate from the configured CA reaches the vehicle's keys."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh
from _emulator_harness import REPO, EmulatorProcess, emulator_command, free_port

from garbi_hil.contract.zenoh_keys import VehicleKeys

K = VehicleKeys()


def info_replies(conf: zenoh.Config, settle_s: float = 1.0) -> list:
    """camera/info replies seen by a session opened with ``conf`` (after it connects)."""
    with zenoh.open(conf) as session:
        time.sleep(settle_s)
        return [r for r in session.get(K.info, timeout=3.0) if r.ok is not None]


def peer_config(endpoint: str, tls: dict | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


@pytest.mark.timeout(60)
def test_config_file_sets_the_session_and_flags_override_it(tmp_path):
    port, other = free_port(), free_port()
    config = tmp_path / "zenoh.json5"
    config.write_text(f"""{{
      // a Zenoh JSON5 file, comments allowed
      mode: "peer",
      listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
      scouting: {{ multicast: {{ enabled: false }} }},
    }}""")
    emu = EmulatorProcess("-c", str(config), zenoh_args=[])
    try:
        assert f"configured by {config}" in emu.startup_line
        replies = info_replies(peer_config(f"tcp/127.0.0.1:{port}"))
        assert len(replies) == 1
        assert json.loads(replies[0].ok.payload.to_bytes())["key"] == K.image
    finally:
        assert emu.stop() == 0
    # --zenoh-listen replaces the file's endpoints
    emu = EmulatorProcess("--config", str(config), zenoh_args=[
        "--zenoh-listen", f"tcp/127.0.0.1:{other}"])
    try:
        assert len(info_replies(peer_config(f"tcp/127.0.0.1:{other}"))) == 1
    finally:
        assert emu.stop() == 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("content", [None, "{ mode: ", '{ "listen": { "endpoints": ["bogus"] } }'])
def test_a_missing_or_bad_config_file_is_one_line_and_exit_2(tmp_path, content):
    path = tmp_path / "zenoh.json5"
    if content is not None:
        path.write_text(content)
    out = subprocess.run(emulator_command("--mavlink", "udpout:127.0.0.1:9", "-c", str(path)),
                         cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("garbi-emulator: error:"), out.stderr


def make_certificates(folder: Path) -> dict[str, str]:
    """A test CA, and a server and a client certificate it signed (localhost, 127.0.0.1)."""
    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True,
                       timeout=60)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
            "ca.pem", "-days", "2", "-subj", "/CN=garbi-test-ca")
    for who in ("server", "client"):
        (folder / f"{who}.ext").write_text(
            "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
        openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{who}.key", "-out",
                f"{who}.csr", "-subj", "/CN=localhost")
        openssl("x509", "-req", "-in", f"{who}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-CAcreateserial", "-out", f"{who}.pem", "-days", "2", "-extfile",
                f"{who}.ext")
    return {name: str(folder / name) for name in ("ca.pem", "server.key", "server.pem",
                                                  "client.key", "client.pem")}


@pytest.mark.timeout(90)
@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_mutual_tls_listener_admits_only_certified_peers(tmp_path):
    certs = make_certificates(tmp_path)
    port = free_port()
    config = tmp_path / "vehicle.json5"
    config.write_text(json.dumps({
        "mode": "peer", "listen": {"endpoints": [f"tls/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {
            "listen_private_key": certs["server.key"], "listen_certificate": certs["server.pem"],
            "root_ca_certificate": certs["ca.pem"], "enable_mtls": True}}}}))
    emu = EmulatorProcess("-c", str(config), zenoh_args=[])
    try:
        endpoint = f"tls/127.0.0.1:{port}"
        certified = {"root_ca_certificate": certs["ca.pem"], "enable_mtls": True,
                     "connect_private_key": certs["client.key"],
                     "connect_certificate": certs["client.pem"]}
        assert len(info_replies(peer_config(endpoint, certified))) == 1
        # a TLS peer without a client certificate, and a plain TCP peer, get nothing
        assert info_replies(peer_config(endpoint, {"root_ca_certificate": certs["ca.pem"]})) \
            == []
        assert info_replies(peer_config(f"tcp/127.0.0.1:{port}")) == []
        assert emu.alive()
    finally:
        assert emu.stop() == 0
