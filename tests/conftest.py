"""Fixtures shared by several test files."""

import pytest
import review_harness


@pytest.fixture(scope="session")
def learn(tmp_path_factory):
    """A finished learn-mode dive log from a real emulator + agent (made once)."""
    return review_harness.learn_dive(tmp_path_factory)


@pytest.fixture(scope="session")
def killed(tmp_path_factory):
    """A dive log whose agent was SIGKILLed mid-dive (made once)."""
    return review_harness.killed_dive(tmp_path_factory)


# --- which environment-dependent tests ran ------------------------------------------------
# CI's log should say whether the tests that need root (network namespaces), MAVProxy, MAVSDK,
# Ray or a WebSocket client ran or were skipped: a green run that skipped them proves less.
ENVIRONMENT_GROUPS = {
    "test_netns.py": "network namespaces (root)",
    "test_mavproxy.py": "MAVProxy ground station",
    "test_mavsdk.py": "MAVSDK ground station",
    "test_mavsdk_grpc.py": "MAVSDK ground station",
    "test_distributed.py": "Ray cluster",
    "test_live_view.py": "Foxglove WebSocket client",
    "test_emulator_live_view.py": "Foxglove WebSocket client",
}
_environment_outcomes: dict[str, dict[str, int]] = {}


def _group_of(nodeid: str) -> str | None:
    return ENVIRONMENT_GROUPS.get(nodeid.split("::", 1)[0].rsplit("/", 1)[-1])


def pytest_runtest_logreport(report):
    group = _group_of(report.nodeid)
    if group is None:
        return
    if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
        counts = _environment_outcomes.setdefault(group, {})
        counts[report.outcome] = counts.get(report.outcome, 0) + 1


def pytest_terminal_summary(terminalreporter):
    terminalreporter.section("environment-dependent tests")
    for group in sorted(set(ENVIRONMENT_GROUPS.values())):
        counts = _environment_outcomes.get(group, {})
        said = ", ".join(f"{n} {outcome}" for outcome, n in sorted(counts.items())) or "none run"
        terminalreporter.write_line(f"{group}: {said}")
