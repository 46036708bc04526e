"""Alignment in training: the paper's nearest match collapses a client's prototypes into
duplicates round by round; the one-to-one match keeps all of them distinct."""

import numpy as np
import pytest

from fedskill.config import ConfigError, config_from_dict
from fedskill.federation_builder import build_federation
from fedskill.rounds.checkpoints import load_latest_checkpoint
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train

# Small data, a high learning rate and two local epochs: prototypes move far enough in
# two rounds for the nearest rule to merge some of them (measured: 17, 19, 20 of 20
# distinct after round 2).
FAST_DRIFT = {
    "data": {"n_trajectories": 610},
    "federation": {"clients": 3, "rounds": 2, "local_epochs": 2, "lr": 0.05, "batch_size": 64},
    "secagg": {"enabled": False},
}


def distinct_prototypes_after_training(match: str, tmp_path) -> list[int]:
    raw = {**FAST_DRIFT, "federation": {**FAST_DRIFT["federation"], "match": match}}
    config = config_from_dict(raw)
    run = prepare_run_dir(config, tmp_path / match)
    train(config, run, progress=False)
    federation = build_federation(config)
    load_latest_checkpoint(run, federation)
    return [len(np.unique(client.prototypes.round(9), axis=0)) for client in federation.clients]


@pytest.mark.slow
def test_nearest_match_collapses_prototypes_and_one_to_one_keeps_them_distinct(tmp_path):
    assert min(distinct_prototypes_after_training("nearest", tmp_path)) < 20
    assert distinct_prototypes_after_training("one_to_one", tmp_path) == [20, 20, 20]


def test_one_to_one_needs_as_many_clusters_as_prototypes():
    with pytest.raises(ConfigError, match="federation.clusters must equal model.prototypes"):
        config_from_dict({"federation": {"clusters": 10}})
    config_from_dict({"federation": {"clusters": 10, "match": "nearest"}})  # the paper's rule allows K < k
