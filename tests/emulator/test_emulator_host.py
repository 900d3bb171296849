"""The emulator's rooms reach the Emulator only through the protocols of
``firmware_emulator.host`` (issue 18: "the emulator's hidden loop made explicit"): every
``emu.<name>`` (``view.<name>``, ``self.emu.<name>``) a room uses is declared by the protocol
it is typed against, down every member that is itself a protocol, and a read-only member is
never assigned; and a running Emulator satisfies every one of them."""

from __future__ import annotations

import ast
import inspect
import typing
from pathlib import Path

import pytest
from _emulator_harness import InProcessEmulator

from firmware_emulator import host

ROOT = Path(__file__).resolve().parents[2]
ROOMS = {
    "dispatch": host.VehicleHost,
    "commands": host.VehicleHost,
    "queries": host.VehicleHost,
    "telemetry": host.VehicleView,
    "param_store": host.ParamHost,
}
"""Each room that gets the Emulator, and the protocol it is typed against."""
HANDLES = ("emu", "view")
"""The names a room gives the Emulator (a parameter, a local, or ``self.<name>``)."""


def _is_protocol(kind) -> bool:
    return isinstance(kind, type) and getattr(kind, "_is_protocol", False) \
        and kind.__module__ == host.__name__


def _members(proto: type) -> dict[str, tuple[str, object]]:
    """name -> ("attribute" | "property" | "method", its type or None) of a host protocol,
    its bases' included."""
    out: dict[str, tuple[str, object]] = {}
    for cls in reversed(proto.__mro__):
        if not _is_protocol(cls):
            continue
        hints = typing.get_type_hints(cls, vars(host))
        for name in cls.__dict__.get("__annotations__", {}):
            out[name] = ("attribute", hints[name])
        for name, value in cls.__dict__.items():
            if name.startswith("_"):
                continue
            if isinstance(value, property):
                ret = typing.get_type_hints(value.fget, vars(host)).get("return")
                out[name] = ("property", ret)
            elif inspect.isfunction(value):
                out[name] = ("method", None)
    return out


def _chain(node: ast.Attribute) -> list[str] | None:
    """``emu.a.b`` / ``self.emu.a.b`` -> ["a", "b"]; None if not rooted at a handle."""
    names = []
    while isinstance(node, ast.Attribute):
        names.append(node.attr)
        node = node.value
    names.reverse()
    if isinstance(node, ast.Name) and node.id in HANDLES:
        return names
    if isinstance(node, ast.Name) and node.id == "self" and names and names[0] in HANDLES:
        return names[1:] or None
    return None


def problems(source: str, proto: type) -> list[str]:
    """Every use of the Emulator in ``source`` that ``proto`` does not allow."""
    tree = ast.parse(source)
    found = []
    outermost = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and id(node) not in outermost:
            inner = node.value
            while isinstance(inner, ast.Attribute):
                outermost.add(id(inner))
                inner = inner.value
            chain = _chain(node)
            if not chain:
                continue
            kind, where = proto, []
            for i, name in enumerate(chain):
                members = _members(kind)
                if name not in members:
                    found.append(f"line {node.lineno}: {'.'.join(where + [name])} is not in "
                                 f"{kind.__name__}")
                    break
                role, kind = members[name]
                where.append(name)
                last = i == len(chain) - 1
                if last and role == "property" and isinstance(node.ctx, ast.Store):
                    found.append(f"line {node.lineno}: {'.'.join(where)} is read-only")
                if not _is_protocol(kind):
                    break  # a concrete type: the import graph sees its uses
        if isinstance(node, ast.arg) and node.arg in HANDLES:
            annotation = ast.unparse(node.annotation) if node.annotation else None
            if annotation != proto.__name__:
                found.append(f"line {node.lineno}: parameter {node.arg} is typed "
                             f"{annotation}, not {proto.__name__}")
    return found


@pytest.mark.parametrize("room", sorted(ROOMS))
def test_each_room_uses_only_what_its_protocol_declares(room):
    source = (ROOT / "firmware_emulator" / f"{room}.py").read_text()
    assert problems(source, ROOMS[room]) == []
    assert f": {ROOMS[room].__name__}" in source  # it is typed against it, not only clean


def test_the_scan_finds_an_undeclared_use_a_write_to_a_view_and_an_untyped_host():
    source = ("def f(emu: VehicleView, view):\n"
              "    emu.config.video\n"
              "    emu.sim.step()\n"
              "    emu.pilot_cmd = (0.0, 0.0)\n"
              "    emu.sim.vehicle.x_m\n"  # allowed: VehicleState is a concrete type
              "class T:\n"
              "    def g(self):\n"
              "        self.emu.mavlink.telemetry.settings\n")
    found = problems(source, host.VehicleView)
    assert sorted(found) == [
        "line 1: parameter view is typed None, not VehicleView",
        "line 2: config is not in VehicleView",
        "line 3: sim.step is not in SimView",
        "line 4: pilot_cmd is read-only",
        "line 8: mavlink is not in VehicleView",
    ], found


def _check(value, proto: type, where: str) -> None:
    assert isinstance(value, proto), f"{where} is no {proto.__name__}"
    for name, (role, kind) in _members(proto).items():
        if role != "method" and _is_protocol(kind):
            _check(getattr(value, name), kind, f"{where}.{name}")


def test_a_running_emulator_satisfies_every_protocol_it_is_handed_as():
    with InProcessEmulator() as box:
        box.run(0.2)
        emu = box.emu
        for proto in (host.VehicleHost, host.VehicleView, host.ParamHost):
            _check(emu, proto, "Emulator")
        # and the rooms hold the Emulator itself, no other way in
        assert emu.mavlink.emu is emu and emu.mavlink.telemetry.view is emu
        assert emu.params.store.emu is emu
