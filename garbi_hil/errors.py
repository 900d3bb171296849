"""The one base of every error garbi-hil raises on purpose.

Library code raises plain library errors (``PolicyFileError``, ``ContractError``,
``LogError``, the two ``LinkError``s, ``StartupError``, ...), all ``GarbiError``s, and knows
nothing of exit codes; the commands map them to exit codes (``garbi_hil.cli_common``), so a
caller embedding the library can catch ``GarbiError`` for "garbi-hil refused this" without
catching every ``Exception``. This module imports nothing, so any layer may use it."""

from __future__ import annotations


class GarbiError(Exception):
    """An expected, explained failure: the message is one line that says what and why."""
