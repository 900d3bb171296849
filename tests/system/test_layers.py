"""The package's layering (issue 18): one base for library errors, mapped to exit codes only
at the command line; one copy of the value checks, importable without the link libraries;
and no import circles between modules."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

from garbi_hil import cli_common
from garbi_hil.agent.errors import LinkDown, LinkError, LogWriteFailed, StartupError
from garbi_hil.contract.errors import ContractError
from garbi_hil.errors import GarbiError
from garbi_hil.io.atomic import UnreadableFile, UnsafeSaveTarget
from garbi_hil.io.policy_file import PolicyFileError
from garbi_hil.link.signing import SigningKeyError
from garbi_hil.review.mcap_records import LogError

ROOT = Path(__file__).resolve().parents[2]


def test_library_errors_share_one_base_and_carry_no_exit_code():
    from firmware_emulator.transport import LinkError as EmulatorLinkError
    from firmware_emulator.zenoh_io import ZenohSetupError

    for error in (PolicyFileError, ContractError, LinkError, EmulatorLinkError, LogError,
                  StartupError, LinkDown, LogWriteFailed, SigningKeyError, ZenohSetupError,
                  UnreadableFile, UnsafeSaveTarget, cli_common.CommandError):
        assert issubclass(error, GarbiError), error
    assert not issubclass(LogError, cli_common.CommandError)  # a library error, not a CLI's
    assert issubclass(ContractError, ValueError)  # callers that catch ValueError still do


def test_the_command_line_maps_library_errors_to_exit_codes():
    assert cli_common.exit_code(LogError("x.mcap: no such file")) == cli_common.EXIT_USAGE
    assert cli_common.exit_code(cli_common.CommandError("boom", code=1)) == 1


def test_the_value_checks_need_no_link_library():
    code = ("import sys, garbi_hil.validation, garbi_hil.contract.messages\n"
            "bad = sorted(m for m in ('zenoh', 'pymavlink') if m in sys.modules)\n"
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=120)


def _imports(path: Path, module: str, known: set[str]) -> set[str]:
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in known:
                name = name.rpartition(".")[0]
            if name and name != module and not module.startswith(name + "."):
                found.add(name)
    return found


def test_no_module_imports_itself_through_others():
    files = {}
    for top in ("garbi_hil", "firmware_emulator"):
        for path in (ROOT / top).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            files[name.removesuffix(".__init__")] = path
    graph = {m: _imports(p, m, set(files)) for m, p in files.items()}
    done: set[str] = set()

    def visit(module: str, trail: list[str]) -> None:
        if module in trail:
            circle = trail[trail.index(module):] + [module]
            raise AssertionError("import circle: " + " -> ".join(circle))
        if module in done:
            return
        for other in sorted(graph[module]):
            visit(other, trail + [module])
        done.add(module)

    for module in sorted(graph):
        visit(module, [])
