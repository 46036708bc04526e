"""A small DP run, trained once per session and shared by the tests that only read it; the
``needs_mdp`` marker's skip."""

import copy
import importlib.util

import pytest

from fedskill.config import config_from_dict
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train

# 610 trajectories: 366 for training, 122 per client; the public size the run derives from
# its configuration (366 / 3, rounded up to two significant figures) is 130, not the count.
SMALL_DP = {
    "data": {"n_trajectories": 610},
    "model": {"prototypes": 6},
    "federation": {"clients": 3, "rounds": 3, "local_epochs": 1, "batch_size": 64, "clusters": 6},
    "dp": {"epsilon": 4.0, "expected_batch_units": 32.0},
}


@pytest.fixture(scope="session")
def small_dp_run(tmp_path_factory):
    """(config, run directory, metrics) of SMALL_DP trained without interruption. Read it only."""
    config = config_from_dict(SMALL_DP)
    run = prepare_run_dir(config, tmp_path_factory.mktemp("small_dp") / "run")
    metrics = train(config, run, progress=False)
    return config, run, metrics


@pytest.fixture
def small_dp_raw() -> dict:
    """SMALL_DP as a fresh raw config dict, for tests that vary it."""
    return copy.deepcopy(SMALL_DP)


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("needs_mdp") and importlib.util.find_spec("icu_sepsis") is None:
        pytest.skip("icu-sepsis is not installed: pip install --no-deps -r requirements/sepsis.txt")
