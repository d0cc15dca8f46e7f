"""Fixtures shared by several test folders. Only what the tests read and never change lives here.

`collection`: the small real collection of helpers.training (highway-env episodes driven by a random teacher,
into Zarr shards) and that teacher; made once per test run and shared, read-only, by the training, agent,
open-loop, DDP and fault tests (a test that damages data copies it first).
`tiny_run`: a tiny DriveAdapter run (4 steps) trained on it once, for the tests that drive or probe an agent.
"""
import pytest


@pytest.fixture(scope="session")
def collection(tmp_path_factory):
    # imported here, not at the top: helpers.training loads torch and highway-env, which most tests never need
    from helpers.training import shared_collection

    return shared_collection(tmp_path_factory)


@pytest.fixture(scope="session")
def tiny_run(collection, tmp_path_factory):
    from distill.train import train
    from helpers.training import tiny_config

    out = tmp_path_factory.mktemp("tiny-run") / "run"
    train(tiny_config(epochs=2), collection.root, collection.teacher, out, max_steps=4, workers=0, threads=1,
          progress=False, val_fraction=0.0)
    return out


# The longest test files, run first: under the README's `-n 2` a file runs whole on one process (pyproject.toml's
# --dist loadfile, in collection order), and the longest one scheduled last would run alone at the end.
LONGEST_FIRST = ("tests/repo/test_demo.py",)


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: item.nodeid.split("::")[0] not in LONGEST_FIRST)  # stable: the rest keep their order
