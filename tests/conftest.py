"""Fixtures shared by several test folders. Only what the tests read and never change lives here.

`collection`: the small real collection of helpers.training (highway-env episodes driven by a random teacher,
into Zarr shards) and that teacher; made once per test run and shared, read-only, by the training, agent,
open-loop, DDP and fault tests (a test that damages data copies it first).
"""
import pytest


@pytest.fixture(scope="session")
def collection(tmp_path_factory):
    # imported here, not at the top: helpers.training loads torch and highway-env, which most tests never need
    from helpers.training import shared_collection

    return shared_collection(tmp_path_factory)
