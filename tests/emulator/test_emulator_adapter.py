"""The pymavlink adapter's bounds: the installed pymavlink is in the tested range, the range
is the one pyproject.toml pins, and every pymavlink internal the adapter touches exists
and behaves as the adapter assumes."""

from __future__ import annotations

import re
import socket
import time
import tomllib

import pytest
from _emulator_harness import REPO

from garbi_hil.link import pymavlink_adapter as adapter
from garbi_hil.link import signing

m = adapter.mavlink2


def test_installed_pymavlink_is_in_the_supported_range():
    assert adapter.check_version() is None, adapter.check_version()
    lo, hi = adapter.SUPPORTED
    assert lo <= adapter.pymavlink_version() < hi


def test_pyproject_pins_pymavlink_to_the_supported_range():
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    spec = next(d for d in deps if re.match(r"pymavlink\b", d))
    found = dict(re.findall(r"(>=|<)\s*([\d.]+)", spec))
    lo, hi = adapter.SUPPORTED

    def version(text):
        parts = tuple(int(p) for p in text.split("."))
        return parts + (0,) * (3 - len(parts))

    assert version(found[">="]) == lo and version(found["<"]) == hi, spec


def _connections():
    udpin = adapter.open_connection("udpin:127.0.0.1:0", 1, 1)
    udpout = adapter.open_connection("udpout:127.0.0.1:9", 1, 1)
    tcpin = adapter.open_connection("tcpin:127.0.0.1:0", 1, 1)
    port = adapter.listen_socket(tcpin).getsockname()[1]
    tcp = adapter.open_connection(f"tcp:127.0.0.1:{port}", 255, 190)
    return {"udpin:": udpin, "udpout:": udpout, "tcpin:": tcpin, "tcp:": tcp}


def test_every_internal_the_adapter_uses_exists():
    mav = adapter.new_parser(None, 1, 1)
    objects = {"parser": mav, "signing": mav.signing}
    conns = _connections()
    objects.update(conns)
    try:
        for role, (cls, names) in adapter.INTERNALS.items():
            assert type(objects[role]).__name__ == cls, role
            for name in names:
                assert hasattr(objects[role], name), f"{cls}.{name} ({role}) is gone"
    finally:
        for conn in conns.values():
            conn.close()


def test_reset_parser_keeps_datagrams_apart():
    sender = adapter.new_parser(None, 255, 190)
    packet = sender.heartbeat_encode(6, 8, 0, 0, 0).pack(sender)
    mav = adapter.new_parser(None, 1, 1)
    assert mav.parse_buffer(packet[:7]) in (None, [])
    assert mav.buf_len() > 0
    adapter.reset_parser(mav)
    assert mav.buf_len() == 0
    msgs = mav.parse_buffer(packet)
    assert [x.get_type() for x in msgs] == ["HEARTBEAT"]


def test_tcpin_accept_and_drop_swap_the_watched_socket():
    tcpin = adapter.open_connection("tcpin:127.0.0.1:0", 1, 1)
    listen = adapter.listen_socket(tcpin)
    try:
        assert adapter.tcp_client_gone(tcpin) and adapter.tcpin_accept(tcpin) is None
        client = socket.create_connection(listen.getsockname(), timeout=2.0)
        for _ in range(100):
            addr = adapter.tcpin_accept(tcpin)
            if addr is not None:
                break
            time.sleep(0.01)
        assert addr is not None and not adapter.tcp_client_gone(tcpin)
        assert tcpin.fd == adapter.stream_socket(tcpin).fileno() != listen.fileno()
        client.close()
        adapter.tcpin_drop_client(tcpin)
        adapter.tcpin_drop_client(tcpin)  # twice: no error (pymavlink may have closed it)
        assert adapter.tcp_client_gone(tcpin) and tcpin.fd == listen.fileno()
    finally:
        tcpin.close()


def test_install_signing_checks_the_signature_before_the_time_stamp():
    key = bytes(range(32))
    guard = signing.ReplayGuard()
    rx = adapter.new_parser(None, 1, 1)
    verifier = signing.Verifier(key, guard)
    adapter.install_signing(rx, verifier, 0)
    tx = adapter.new_parser(None, 255, 190)
    tx.signing.secret_key, tx.signing.sign_outgoing = key, True
    tx.signing.timestamp = signing.timestamp_now()
    genuine = bytearray(tx.heartbeat_encode(6, 8, 0, 0, 0).pack(tx))
    forged = bytearray(genuine)
    forged[-12:-6] = (2**48 - 1).to_bytes(6, "little")  # far-future stamp, junk signature
    assert [x.get_type() for x in rx.parse_buffer(bytes(forged))] == ["BAD_DATA"]
    assert verifier.counts.bad_signature == 1 and not guard.streams
    assert [x.get_type() for x in rx.parse_buffer(bytes(genuine))] == ["HEARTBEAT"]
    assert [x.get_type() for x in rx.parse_buffer(bytes(genuine))] == ["BAD_DATA"]  # replay
    assert verifier.counts.replayed == 1
    # a second verifier on the same guard (another link) refuses the same packet too
    rx2 = adapter.new_parser(None, 1, 1)
    other = signing.Verifier(key, guard)
    adapter.install_signing(rx2, other, 1)
    assert [x.get_type() for x in rx2.parse_buffer(bytes(genuine))] == ["BAD_DATA"]
    assert other.counts.replayed == 1


@pytest.mark.parametrize("raw, signed", [(b"\xfd\x09\x01", True), (b"\xfd\x09\x00", False),
                                         (b"\xfe\x09\x00", False), (b"", False)])
def test_is_signed_failure(raw, signed):
    assert adapter.is_signed_failure(raw) is signed
