"""garbi-router: the configuration file's listen endpoints and mutual TLS apply.

A real router process is started with ``-c FILE`` asking for ``tls/127.0.0.1:PORT`` with
``enable_mtls``. Zenoh clients (client mode fails to open when it cannot reach a router)
prove where it listens and what it accepts: a client holding a certificate from the CA
opens and exchanges a sample through it; a plain TCP client, a TLS client without a
certificate and one with another CA's certificate cannot open at all. Certificates come
from tests/agent/test_agent_tls.py's helpers (``cryptography``).
"""

from __future__ import annotations

import json
import threading

import pytest
import zenoh
from agent_harness import Processes, wait_for
from tls_pki import make_ca, make_leaf, tls_block

from garbi_hil.rig import router
from garbi_hil.rig.loopback import free_port


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("router_pki")
    ca = make_ca(d / "ca", "garbi test CA")
    make_leaf(d / "router", ca)
    make_leaf(d / "peer", ca)
    make_leaf(d / "rogue", make_ca(d / "rogue_ca", "someone else"))
    return d


def client(endpoint: str, tls: dict | None = None):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


def mtls_file(tmp_path, pki, port: int):
    path = tmp_path / "router.json5"
    path.write_text(json.dumps({  # JSON is JSON5
        "mode": "router", "listen": {"endpoints": [f"tls/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls_block(pki, "ca", "router", listen=True)}}}))
    return path


@pytest.mark.timeout(60)
def test_config_files_mutual_tls_endpoint_is_where_the_router_listens(tmp_path, pki):
    port = free_port()
    config = mtls_file(tmp_path, pki, port)
    out = tmp_path / "router.log"
    endpoint = f"tls/127.0.0.1:{port}"
    with Processes() as procs:
        process = procs.start(["-m", "garbi_hil.rig.router", "-c", str(config), "--duration", "50"],
                              out)
        assert wait_for(lambda: "listening on" in out.read_text(), 20), process.tail()
        line = out.read_text().splitlines()[0]
        assert f"listening on {endpoint} (mutual TLS)" in line, line
        certified = tls_block(pki, "ca", "peer", listen=False)
        with client(endpoint, certified) as a, client(endpoint, certified) as b:
            got = threading.Event()
            with b.declare_subscriber("garbi/test/router", lambda s: got.set()):
                # the subscription reaches a through the router: put until it arrives
                assert wait_for(lambda: a.put("garbi/test/router", b"x") or got.is_set(), 10)
        refused = [
            ("plain TCP", f"tcp/127.0.0.1:{port}", None),
            ("TLS without a certificate", endpoint, tls_block(pki, "ca", None, listen=False)),
            ("another CA's certificate", endpoint,
             tls_block(pki, "rogue_ca", "rogue", listen=False)),
        ]
        for what, where, tls in refused:
            with pytest.raises(zenoh.ZError):
                client(where, tls).close()
                pytest.fail(f"a client with {what} reached the router")
        assert process.poll() is None, process.tail()


def test_flags_replace_only_what_they_name(tmp_path, pki):
    config = mtls_file(tmp_path, pki, 7700)

    def built(*argv: str):
        conf = router.build_config(router.build_parser().parse_args(list(argv)))
        return conf, json.loads(conf.get_json("listen/endpoints"))

    conf, listen = built("-c", str(config), "-e", "tcp/127.0.0.1:7448")
    assert listen == ["tls/127.0.0.1:7700"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert router.describe(conf) == ("listening on tls/127.0.0.1:7700 (mutual TLS); connecting to "
                              "tcp/127.0.0.1:7448")
    conf, listen = built("-c", str(config), "-l", "tls/127.0.0.1:7701")
    assert listen == ["tls/127.0.0.1:7701"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    # a file that names no endpoints: this host only, not Zenoh's every interface
    bare = tmp_path / "bare.json5"
    bare.write_text('{transport: {link: {tls: {enable_mtls: true}}}}')
    assert built("-c", str(bare))[1] == ["tcp/127.0.0.1:7447"]
    # without a file: this host only, no scouting
    conf, listen = built()
    assert listen == [router.DEFAULT_LISTEN] == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert router.describe(conf) == "listening on tcp/127.0.0.1:7447"
