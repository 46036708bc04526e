"""The per-client PrivacyEngine: calibrated once, never reset, JSON state, ledger record."""

import json

import numpy as np
import pytest

from audit.ledger import PrivacyLedger, read_entries
from privacy.dp import PrivacyEngine, SecureRandom, TrainingPlan

PLAN = TrainingPlan(public_units=400, expected_batch_units=20, rounds=4, local_epochs=1)


def _engine(**changes) -> PrivacyEngine:
    settings = dict(target_epsilon=1.0, delta=1e-3, max_grad_norm=1.0, plan=PLAN, privacy_unit="trajectory")
    settings.update(changes)
    return PrivacyEngine(**{"random": SecureRandom(bytes(32)), **settings})


def test_rounds_spend_the_plan_and_the_state_survives_a_json_restart(tmp_path):
    engine = _engine()
    epsilons = []
    for round_index in range(2):
        assert engine.check_round().allowed
        engine.spend(PLAN.steps_per_round)
        epsilons.append(engine.record(3, round_index, PLAN.steps_per_round, False, "trained").epsilon)
    assert 0 < epsilons[0] < epsilons[1]

    restarted = _engine(random=None)
    restarted.load_state_dict(json.loads(json.dumps(engine.state_dict())))
    assert restarted.epsilon == engine.epsilon  # continues, does not restart
    for _ in range(2):
        assert restarted.check_round().allowed
        restarted.spend(PLAN.steps_per_round)
    assert 0.95 <= restarted.epsilon <= 1.0
    assert not restarted.check_round().allowed  # a fifth round would overshoot

    ledger = PrivacyLedger(tmp_path / "ledger.jsonl")
    ledger.append_record(restarted.record(3, 4, 0, True, restarted.check_round().reason))
    (entry,) = read_entries(tmp_path / "ledger.jsonl")
    assert entry["round"] == 5  # round index 4 is the fifth round: the record counts from 1
    assert entry["total_steps"] == PLAN.total_steps and entry["skipped"] is True
    assert entry["adjacency"] == "add/remove one trajectory" and entry["accountant"] == "opacus.prv"


def test_a_saved_state_from_another_budget_is_refused():
    state = _engine().state_dict()
    with pytest.raises(ValueError, match="target_epsilon"):
        _engine().load_state_dict({**state, "target_epsilon": 2.0})
    with pytest.raises(ValueError, match="delta"):
        _engine(delta=0.0)


def test_poisson_sampling_includes_each_unit_independently_at_the_sample_rate():
    engine = _engine()
    sizes = [len(engine.sample_units(PLAN.public_units)) for _ in range(400)]
    assert np.mean(sizes) == pytest.approx(PLAN.expected_batch_units, rel=0.05)
    assert np.var(sizes) == pytest.approx(400 * 0.05 * 0.95, rel=0.25)  # binomial, not fixed
    # The rate is the plan's (from the public size); the count sampled is the client's own.
    held = [len(engine.sample_units(1000)) for _ in range(400)]
    assert np.mean(held) == pytest.approx(1000 * PLAN.sample_rate, rel=0.05)
