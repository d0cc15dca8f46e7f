"""Fixtures of the tests that drive or probe a trained distillation agent (test_agent, test_closed_loop_bev)."""
import pytest


@pytest.fixture(scope="session")
def run_dir(tiny_run):
    """The session's tiny DriveAdapter run (tests/conftest.py), read-only."""
    return tiny_run


@pytest.fixture(scope="session")
def observations():
    """Real observations of one short merge episode, full and with sensors at every step; never modified."""
    from helpers.training import recorded_observations

    return recorded_observations()
