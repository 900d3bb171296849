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
