"""How a dive ends early; ``garbi_hil.agent.cli`` maps each to its exit code."""

from __future__ import annotations

from garbi_hil.errors import GarbiError


class StartupError(GarbiError):
    """Bad configuration, policy or checkpoint: exit code 2."""


class LinkError(StartupError):
    """The link cannot be set up (bad connection string, key or endpoint): exit code 2."""


class LinkDown(GarbiError):
    """The link never came up, or the vehicle is not one this agent may drive: exit code 3."""


class LogWriteFailed(GarbiError):
    """Writing the dive log failed mid-dive: exit code 4 (after the vehicle was made safe)."""


class VehicleLost(GarbiError):
    """Heartbeat silence or liveliness token gone, in the middle of a dive."""


class Stop(Exception):
    """SIGINT/SIGTERM, or the --duration is over."""
