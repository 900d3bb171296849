"""garbi-agent's flags come from AgentConfig's fields by their resolved types: a new field
of any supported type (here ``Path | None``, which the old table of type strings did not
list and failed on with a KeyError) needs no change to the command line code."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Optional  # noqa: UP035 - the old spelling must work too

import pytest

from garbi_hil.agent import cli
from garbi_hil.agent.config import AgentConfig


@dataclass
class ExtendedConfig(AgentConfig):
    trace_dir: Path | None = dataclasses.field(
        default=None, metadata={"help": "Where to write traces."})
    extra_files: list[Path] | None = dataclasses.field(
        default=None, metadata={"help": "Repeatable.", "metavar": "FILE"})
    old_style: Optional[int] = dataclasses.field(  # noqa: UP045
        default=None, metadata={"help": "An Optional[int]."})
    verbose: bool | None = dataclasses.field(default=None, metadata={"help": "Tri-state."})


def test_a_new_path_or_none_field_becomes_a_flag(monkeypatch):
    monkeypatch.setattr(cli, "AgentConfig", ExtendedConfig)
    unset = cli.parse_config([])
    assert unset.trace_dir is None and unset.extra_files is None and unset.verbose is None
    config = cli.parse_config(["--trace-dir", "runs/t", "--extra-files", "a", "--extra-files",
                               "b", "--old-style", "7", "--no-verbose"])
    assert config.trace_dir == Path("runs/t")
    assert config.extra_files == [Path("a"), Path("b")]
    assert config.old_style == 7 and config.verbose is False


def test_the_shipped_flags_keep_their_types():
    config = cli.parse_config(["--episodes", "3", "--alpha", "0.5", "--zenoh-connect", "tcp/x",
                               "--zenoh-connect", "tcp/y", "--no-reset-trace", "--learn"])
    assert config.episodes == 3 and config.alpha == 0.5
    assert config.zenoh_connect == ["tcp/x", "tcp/y"]
    assert config.reset_trace is False and config.learn is True and config.reset is True
    assert cli.parse_config(["--no-reset"]).reset is False


def test_a_field_with_no_command_line_form_is_refused_by_name(monkeypatch):
    @dataclass
    class Odd(AgentConfig):
        table: dict = dataclasses.field(default_factory=dict, metadata={"help": "?"})

    monkeypatch.setattr(cli, "AgentConfig", Odd)
    with pytest.raises(TypeError, match="Odd.table"):
        cli.build_parser()
