"""Exit codes in one place (issue 18): every console script's ``main`` turns a library error
(a ``GarbiError``) into its exit code through ``cli_common.exit_code`` and nothing else, and
each command, given bad input, exits with its documented code and one line on stderr."""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from garbi_hil.rig.loopback import environment

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def _source(module: str) -> Path:
    path = ROOT.joinpath(*module.split("."))
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def _library_errors() -> set[str]:
    """The names of GarbiError and every class that derives from it, in the two packages."""
    bases: dict[str, set[str]] = {}
    for top in ("garbi_hil", "firmware_emulator"):
        for path in (ROOT / top).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ClassDef):
                    bases.setdefault(node.name, set()).update(
                        b.id if isinstance(b, ast.Name) else b.attr for b in node.bases
                        if isinstance(b, ast.Name | ast.Attribute))
    found = {"GarbiError"}
    while grown := {n for n, b in bases.items() if b & found and n not in found}:
        found |= grown
    return found


def _caught(handler: ast.ExceptHandler) -> set[str]:
    kinds = handler.type.elts if isinstance(handler.type, ast.Tuple) else [handler.type]
    return {k.id if isinstance(k, ast.Name) else k.attr for k in kinds
            if isinstance(k, ast.Name | ast.Attribute)}


def _calls_exit_code(handler: ast.ExceptHandler) -> bool:
    return any(isinstance(n, ast.Call) and getattr(n.func, "id", None) == "exit_code"
               for n in ast.walk(handler))


def routing_problems(source: str, function: str, library: set[str]) -> list[str]:
    """What is wrong with how ``function`` in ``source`` maps library errors."""
    main = next((n for n in ast.walk(ast.parse(source))
                 if isinstance(n, ast.FunctionDef) and n.name == function), None)
    if main is None:
        return [f"no function {function}"]
    handlers = [h for h in ast.walk(main) if isinstance(h, ast.ExceptHandler) and h.type]
    problems = [f"line {h.lineno}: catches {', '.join(sorted(_caught(h) & library))} "
                "without exit_code" for h in handlers
                if _caught(h) & library and not _calls_exit_code(h)]
    if not any("GarbiError" in _caught(h) for h in handlers):
        problems.append("no handler for GarbiError: a library error would be a traceback")
    return problems


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_every_console_script_maps_library_errors_only_through_exit_code(script):
    module, function = SCRIPTS[script].split(":")
    assert routing_problems(_source(module).read_text(), function, _library_errors()) == []


def test_the_check_finds_a_command_that_picks_its_own_code():
    source = ("def main():\n"
              "    try:\n"
              "        run()\n"
              "    except PolicyFileError as exc:\n"
              "        return fail(str(exc), 2)\n")
    assert routing_problems(source, "main", {"GarbiError", "PolicyFileError"}) == [
        "line 4: catches PolicyFileError without exit_code",
        "no handler for GarbiError: a library error would be a traceback"]


def _bad_policy(tmp: Path) -> str:
    path = tmp / "bad.npz"
    path.write_bytes(b"not a policy")
    return str(path)


def _a_file(tmp: Path) -> str:
    path = tmp / "a-file"
    path.write_text("")
    return str(path)


CASES = {
    # command: (arguments given the test's folder, documented exit code, words in the line)
    "garbi-agent": (lambda t: ["--policy", _bad_policy(t)], 2, "bad.npz"),
    "garbi-emulator": (lambda t: ["--signing-key", str(t / "none.key")], 2, "none.key"),
    "garbi-eval": (lambda t: [_bad_policy(t), "--out", str(t / "eval")], 2, "bad.npz"),
    "garbi-log": (lambda t: ["summary", str(t / "none.mcap")], 2, "none.mcap"),
    "garbi-netem": (lambda t: ["--udp", "nowhere"], 2, "--udp"),
    "garbi-router": (lambda t: ["-c", str(t / "none.json5")], 2, "none.json5"),
    "garbi-sweep": (lambda t: ["--out", _a_file(t)], 2, "a-file"),
    "garbi-train": (lambda t: ["--out", _a_file(t)], 2, "a-file"),
    "garbi-transfer": (lambda t: [_bad_policy(t), "--out", str(t / "transfer")], 2,
                       "bad.npz"),
}


def test_every_console_script_has_a_bad_input_case():
    assert sorted(CASES) == sorted(SCRIPTS)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_bad_input_is_one_line_and_the_documented_exit_code(tmp_path, script):
    make_args, code, words = CASES[script]
    module, function = SCRIPTS[script].split(":")
    run = f"import sys; from {module} import {function}; sys.exit({function}())"
    done = subprocess.run([sys.executable, "-c", run, *make_args(tmp_path)], cwd=tmp_path,
                          env=environment(), capture_output=True, text=True, timeout=90)
    err = done.stderr.strip()
    assert done.returncode == code, (done.returncode, err)
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith(f"{script}: ") and words in err, err
