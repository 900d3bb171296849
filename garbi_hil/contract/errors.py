"""The contract's one error type."""

from __future__ import annotations

from garbi_hil.errors import GarbiError


class ContractError(GarbiError, ValueError):
    """Input that breaks the HIL contract: wrong type, out of range, not finite, too big.

    ``what`` names the message (``"frame attachment"``, ``"sim/reset reply"``, ...) so that
    a counter or a log event can say which kind of input was refused."""

    def __init__(self, what: str, why: str):
        super().__init__(f"{what}: {why}")
        self.what = what
        self.why = why
