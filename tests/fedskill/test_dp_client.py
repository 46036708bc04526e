"""PrivateTrainer: the DP LocalUpdate over a run, its budget, its record, its resume."""

import dataclasses
import json

import dp_accounting
import numpy as np
import pytest
import torch
from dp_accounting import pld, rdp
from torch import nn

from fedskill.config import Config, DataConfig, DPConfig, SepsisDataConfig, config_from_dict
from fedskill.config.dp_plan import public_units
from fedskill.data.splits import partition, split_trajectories
from fedskill.data.types import Trajectory
from fedskill.dp_client import PrivateTrainer
from fedskill.federation_builder import build_federation
from privacy.dp import SecureRandom

TARGET = 1.0
# Client 0 holds 90 trajectories: q = 4.5 / 90 = 0.05, 20 steps an epoch and a round, 80 in
# all; the same plan as tests/privacy/test_dp_accounting.py, so one calibration serves both.
RAW = {
    "data": {"n_trajectories": 300},
    "model": {"prototypes": 6},
    "federation": {"clients": 2, "rounds": 4, "local_epochs": 1, "clusters": 6},
    # A narrow policy: these tests are about privacy, not accuracy.
    "dp": {"epsilon": TARGET, "delta": 1e-3, "expected_batch_units": 4.5, "hidden": 16},
}

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture
def any_noise(monkeypatch):
    """For tests about the update, not the budget: skip the (slow) calibration, with
    enough noise that the guard never refuses."""
    monkeypatch.setattr("privacy.dp.engine.calibrate_noise_multiplier", lambda *args: 20.0)


def _setup(**sections):
    raw = {key: {**RAW.get(key, {}), **sections.get(key, {})} for key in RAW.keys() | sections.keys()}
    config = config_from_dict(raw)
    federation = build_federation(config)
    return config, federation, federation.clients[0]


def _trainer(config, client, key=bytes(32)) -> PrivateTrainer:
    return PrivateTrainer(client, config, random=SecureRandom(key))


def _run(trainer, federation, rounds):
    entries = []
    for round_index in rounds:
        update = trainer.local_update(federation.model, federation.server.shared, round_index)
        entries.append((update, trainer.ledger_fields(round_index)))
    return entries


def _recompute(entries, accountant) -> float:
    """What the audit does: from the ledger fields alone, with another accountant."""
    steps = {}
    for e in entries:
        mechanism = (e["sample_rate"], e["noise_multiplier"])
        steps[mechanism] = steps.get(mechanism, 0) + e["steps"]
    for (q, sigma), count in steps.items():
        event = dp_accounting.PoissonSampledDpEvent(q, dp_accounting.GaussianDpEvent(sigma))
        accountant.compose(dp_accounting.SelfComposedDpEvent(event, count))
    return accountant.get_epsilon(entries[-1]["delta"])


@pytest.mark.slow
def test_a_planned_run_ends_in_budget_records_every_round_and_the_guard_then_refuses():
    config, federation, client = _setup()
    trainer = _trainer(config, client)
    entries = _run(trainer, federation, range(4))
    records = [fields for _, fields in entries]
    assert all(update is not None and update.prototypes.shape == (6, 4) for update, _ in entries)
    epsilons = [r["epsilon"] for r in records]
    assert epsilons == sorted(epsilons) and epsilons[0] > 0  # continues across rounds
    assert 0.95 * TARGET <= epsilons[-1] <= TARGET
    assert [r["steps"] for r in records] == [20] * 4
    assert [r["round"] for r in records] == [1, 2, 3, 4]  # round indices 0-3, numbered from 1
    assert records[-1]["total_steps"] == sum(r["steps"] for r in records) == 80
    assert {r["privacy_unit"] for r in records} == {"trajectory"} and not any(r["skipped"] for r in records)
    # The audit's independent recomputation from the ledger fields.
    assert _recompute(records, pld.PLDAccountant()) == pytest.approx(epsilons[-1], abs=0.03)
    assert _recompute(records, rdp.RdpAccountant()) >= epsilons[-1]

    # A fifth round was not planned: it would overshoot, so nothing is trained or sent.
    before = federation.model.prototypes.detach().clone()
    assert trainer.local_update(federation.model, federation.server.shared, 4) is None
    refused = trainer.ledger_fields(4)
    assert refused["skipped"] and "budget guard" in refused["reason"] and refused["steps"] == 0
    assert refused["epsilon"] == epsilons[-1] and refused["total_steps"] == records[-1]["total_steps"]
    assert torch.equal(federation.model.prototypes, before)


def test_the_default_delta_is_a_tenth_of_one_over_the_public_size(any_noise):
    config, _, client = _setup(dp={"delta": None})
    assert PrivateTrainer(client, config).delta == 1e-3  # public size 90: 1 / 900, rounded down
    config, _, client = _setup(dp={"delta": None, "public_units": 5000})
    assert PrivateTrainer(client, config).delta == 2e-5


@pytest.mark.slow
def test_a_resumed_trainer_continues_the_budget_and_a_dropped_round_spends_nothing():
    config, federation, client = _setup()
    first = _trainer(config, client)
    _run(first, federation, [0])
    saved = json.dumps(first.state_dict())  # what the checkpoint holds

    resumed = _trainer(config, client, key=None)  # a new process: fresh OS-seeded noise
    resumed.load_state_dict(json.loads(saved))
    dropped = resumed.ledger_fields(1)  # the client was absent in round index 1 (the second round)
    assert dropped["skipped"] and dropped["steps"] == 0 and dropped["epsilon"] == first.epsilon
    _, after = _run(resumed, federation, [2])[0]
    assert after["total_steps"] == 2 * resumed.engine.plan.steps_per_round
    _run(first, federation, [2])
    assert after["epsilon"] == first.epsilon  # as if never interrupted


@pytest.mark.parametrize("change", [{"loss": {"l3": 0.0}}, {"federation": {"algorithm": "fedprox", "mu": 5.0}}])
def test_data_independent_terms_change_the_private_update(change, any_noise):
    updates = []
    for sections in ({"federation": {"algorithm": "fedprox", "mu": 0.0}} if "federation" in change else {}, change):
        config, federation, client = _setup(**sections)
        trainer = _trainer(config, client)  # same key: same Poisson samples, same noise
        updates.append(trainer.local_update(federation.model, federation.server.shared, 0))
    assert not np.allclose(updates[0].shared, updates[1].shared) or not np.allclose(
        updates[0].prototypes, updates[1].prototypes
    )


def test_empty_poisson_samples_are_noise_only_steps(monkeypatch, any_noise):
    config, federation, client = _setup()
    trainer = _trainer(config, client)
    monkeypatch.setattr(trainer.engine, "sample_units", lambda n_units: np.array([], dtype=np.int64))
    start = federation.server.shared.copy()
    update = trainer.local_update(federation.model, start, 0)
    assert update is not None and not np.allclose(update.shared, start)  # moved by noise alone
    assert trainer.ledger_fields(0)["steps"] == trainer.engine.plan.steps_per_round


def test_segment_units_are_recorded_as_the_weaker_adjacency(any_noise):
    # delta 1e-4: RAW's 1e-3 is too large for the 225 segments client 0 holds (delta x units > 0.1).
    segment = {"privacy_unit": "segment", "expected_batch_units": 40, "public_units": 800, "delta": 1e-4}
    config, federation, client = _setup(dp=segment)
    trainer = _trainer(config, client)
    assert trainer.n_units == client.train_segments.n_segments and trainer.engine.plan.public_units == 800
    _, fields = _run(trainer, federation, [0])[0]
    assert fields["adjacency"] == "add/remove one segment" and fields["privacy_unit"] == "segment"


def test_dp_needs_a_target_and_mean_reduction(any_noise):
    config, _, client = _setup()
    # Not through config_from_dict, which refuses dp settings (RAW's delta) without epsilon.
    without_target = dataclasses.replace(config, dp=dataclasses.replace(config.dp, epsilon=None))
    with pytest.raises(ValueError, match="epsilon"):
        PrivateTrainer(client, without_target)
    config, _, client = _setup(loss={"reduction": "sum"})
    with pytest.raises(ValueError, match="reduction"):
        PrivateTrainer(client, config)


def test_the_dp_evidence_weight_is_the_one_the_private_update_uses(any_noise):
    updates = []
    for weight in (None, 5.0):  # None: loss.l2, as in non-private training
        config, federation, client = _setup(dp={"evidence_weight": weight})
        updates.append(_trainer(config, client).local_update(federation.model, federation.server.shared, 0))
    assert not np.allclose(updates[0].prototypes, updates[1].prototypes)


def test_the_dp_policy_width_and_activation_apply_to_dp_runs_only():
    policies = {}
    # Without epsilon a config may keep the DP tuning settings, not RAW's guarantee settings.
    guarantee = {None: {"delta": None, "expected_batch_units": DPConfig().expected_batch_units}, TARGET: {}}
    for epsilon in (None, TARGET):
        _, federation, _ = _setup(
            dp={"epsilon": epsilon, "hidden": 16, "activation": "tanh", **guarantee[epsilon]},
            model={"hidden": 24, "activation": "relu"},
        )
        layers = federation.model.policy.layers
        policies[epsilon] = (layers[0].out_features, type(layers[1]), type(layers[3]))
    assert policies == {None: (24, nn.ReLU, nn.ReLU), TARGET: (16, nn.Tanh, nn.Tanh)}


def test_dp_settings_left_unset_keep_the_model_settings():
    _, federation, _ = _setup(dp={"hidden": None, "activation": None}, model={"hidden": 24, "activation": "relu"})
    layers = federation.model.policy.layers
    assert (layers[0].out_features, type(layers[1])) == (24, nn.ReLU)


@pytest.mark.parametrize(
    ("data", "expected"),
    [
        (DataConfig(), 2900),  # 14195 x 0.6 = 8517 over 3 sites: 2839, up to 2900
        (DataConfig(source="sepsis"), 2300),  # 11419 x 0.6 = 6851.4 over 3: 2283.8, up to 2300
        (DataConfig(source="sepsis", sepsis=SepsisDataConfig(n_trajectories=1000)), 200),
    ],
)
def test_the_public_size_comes_from_the_selected_sources_planned_count(data, expected):
    """Not through config_from_dict, which checks that the sepsis MDP is installed: this
    test reads no data."""
    config = Config(data=data)
    assert public_units(config) == expected
    # At least each site's true training count under the run's split and partition.
    placeholders = [
        Trajectory(i, np.zeros((1, 1), np.float32), np.zeros(1, np.int64)) for i in range(data.planned_trajectories)
    ]
    train, _, _ = split_trajectories(placeholders)
    assert max(len(part) for part in partition(train, config.federation.clients)) <= expected
