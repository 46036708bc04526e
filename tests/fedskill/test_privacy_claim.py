"""The DP claim of a run holds as written: nothing computed from a client's data leaves it
unless it is a DP output, the accountant never restarts, delta is small against the
public size, the start-up self-test can see coupling, and unsound settings are refused."""

import json
import math
import re
from dataclasses import asdict, fields

import numpy as np
import pytest

from audit.ledger import read_entries
from fedskill.cli import main
from fedskill.config import ConfigError, config_from_dict
from fedskill.config.dp_plan import run_delta, training_plan
from fedskill.dp_client import PrivateTrainer
from fedskill.dp_selftest import TOLERANCE, TRIALS, decomposability_selftest, negative_controls
from fedskill.federation_builder import build_federation
from fedskill.rounds.algorithm import RoundReport
from fedskill.rounds.site import selftest_record
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train
from privacy.dp.calibration import default_delta

pytestmark = pytest.mark.usefixtures("one_thread")


def _numbers(value):
    """Every number anywhere in a JSON value."""
    if isinstance(value, bool):
        return
    if isinstance(value, (int, float)):
        yield float(value)
    elif isinstance(value, dict):
        for item in value.values():
            yield from _numbers(item)
    elif isinstance(value, list):
        for item in value:
            yield from _numbers(item)


@pytest.mark.slow
def test_no_released_number_is_a_clients_trajectory_count_or_computed_from_it(small_dp_run):
    config, run, _ = small_dp_run
    counts = [len(c.train_trajectories) for c in build_federation(config).clients]
    assert len(set(counts)) == 1 and counts[0] != 130  # the count is not the public figure
    n = counts[0]
    leaks = {float(n), float(sum(counts)), 32.0 / n, 1.0 / n}
    for view in sorted((run / "server_view").glob("*.json")):
        decoded = json.loads(view.read_text())["decoded_sum"]
        assert not leaks & {float(x) for x in decoded}, f"{view.name} decodes a count"
    for entry in read_entries(run / "ledger.jsonl"):
        found = [x for x in _numbers(entry) if any(np.isclose(x, leak, rtol=1e-12, atol=0) for leak in leaks)]
        assert not found, f"ledger entry {entry['kind']} holds {found}, computed from n = {n}"


@pytest.mark.slow
def test_the_released_sums_and_ledger_do_not_change_with_a_clients_size(tmp_path, small_dp_raw):
    """Two federations whose clients hold different numbers of trajectories, with the same
    declared public size: the weight sums and every dp_round field but the noise are equal."""
    released = []
    for n_trajectories in (610, 640):
        raw = {
            **small_dp_raw,
            "data": {"n_trajectories": n_trajectories},
            "dp": {**small_dp_raw["dp"], "public_units": 150},
        }
        raw["federation"] = {**small_dp_raw["federation"], "rounds": 1}
        config = config_from_dict(raw)
        run = prepare_run_dir(config, tmp_path / str(n_trajectories))
        train(config, run, progress=False)
        weights = [json.loads(v.read_text()) for v in sorted((run / "server_view").glob("*.json"))]
        weight_sums = [v["decoded_sum"][-1] for v in weights if v["purpose"].endswith("/weights")]
        dp_rounds = [
            {k: v for k, v in e.items() if k not in ("hash", "prev", "time")}
            for e in read_entries(run / "ledger.jsonl")
            if e["kind"] == "dp_round"
        ]
        released.append((weight_sums, dp_rounds))
    assert released[0] == released[1]
    assert released[0][0] == [pytest.approx(3 * 150.0)]


@pytest.mark.slow
def test_a_resume_without_a_clients_accountant_state_is_refused(
    tmp_path, capsys, train_interrupted_after_first_round, small_dp_raw
):
    config = config_from_dict(small_dp_raw)
    run = prepare_run_dir(config, tmp_path / "run")
    train_interrupted_after_first_round(config, run)
    (run / "clients" / "0" / "accountant.json").unlink()
    ledger_before = (run / "ledger.jsonl").read_bytes()
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "client 0" in err[0] and "accountant" in err[0], err
    assert (run / "ledger.jsonl").read_bytes() == ledger_before


def test_a_site_holding_more_units_than_its_delta_allows_refuses_without_telling_its_size(
    tmp_path, capsys, small_dp_raw
):
    """A Dirichlet partition gives client 2 286 training trajectories against a public size
    of 130, whose default delta 7e-4 gives 7e-4 x 286 = 0.2 > 0.1 there: the site refuses,
    in one line that names no size, and nothing it wrote holds its size."""
    raw = {**small_dp_raw, "federation": {**small_dp_raw["federation"], "partition": "dirichlet", "rounds": 1}}
    config = config_from_dict(raw)
    sizes = [len(c.train_trajectories) for c in build_federation(config).clients]
    assert sizes == [58, 22, 286] and run_delta(config) == 7e-4
    path = tmp_path / "run.yaml"
    path.write_text(json.dumps(raw))
    run = tmp_path / "run"
    capsys.readouterr()
    assert main(["train", "--config", str(path), "--out", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "error: client 2 holds more privacy units than delta 0.0007 allows (delta x units must be at most 0.1); "
        "declare a dp.public_units of at least its size, or set dp.delta to at most 0.1 over its size"
    ]
    for ledger in run.rglob("ledger.jsonl"):
        for entry in read_entries(ledger):
            assert 286.0 not in set(_numbers(entry)), f"ledger entry {entry['kind']} holds client 2's size"
    assert not list(run.rglob("server_view/*.json"))  # nothing was uploaded
    trainers = [PrivateTrainer(c, config) for c in build_federation(config).clients[:2]]  # 58 and 22 units: fine
    assert [t.n_units for t in trainers] == [58, 22]


@pytest.mark.parametrize("n", [10, 122, 999, 1000, 2839, 2900, 9999, 10_000, 123_456])
def test_the_default_delta_is_at_most_one_over_ten_n(n):
    assert 0 < default_delta(n) <= 1 / (10 * n)


def _batch_normalised(unit_losses):
    """A loss divided by the realised batch size: every unit's gradient depends on how
    many companions it has."""

    def losses(output, batch, config):
        values = unit_losses(output, batch, config)
        return values * 4.0 / len(values)

    return losses


def test_the_selftest_fails_a_loss_normalised_by_the_realised_batch_size(monkeypatch, small_dp_raw):
    config = config_from_dict(small_dp_raw)
    federation = build_federation(config)
    import fedskill.dp_client as dp_client

    monkeypatch.setattr(dp_client, "unit_losses", _batch_normalised(dp_client.unit_losses))
    result = decomposability_selftest(federation.model, federation.clients[0].train_segments, config)
    passed = result[0] if isinstance(result, tuple) else result.passed
    assert not passed


def _floored_batch_mean(unit_losses):
    """A loss divided by max(U, 8): coupled only in batches of more than 8 units."""

    def losses(output, batch, config):
        values = unit_losses(output, batch, config)
        return values * 8.0 / max(len(values), 8)

    return losses


def test_the_selftest_fails_a_loss_divided_by_a_floored_batch_size(monkeypatch, small_dp_raw):
    """Coupled at the run's batch sizes (32 units expected), not at 2 and 5 units."""
    config = config_from_dict(small_dp_raw)
    federation = build_federation(config)
    import fedskill.dp_client as dp_client

    monkeypatch.setattr(dp_client, "unit_losses", _floored_batch_mean(dp_client.unit_losses))
    result = decomposability_selftest(federation.model, federation.clients[0].train_segments, config)
    assert not result.passed and result.relative_change > TOLERANCE


def test_the_selftest_catches_the_rows_and_floored_batch_size_controls(small_dp_raw):
    config = config_from_dict(small_dp_raw)
    federation = build_federation(config)
    controls = negative_controls(federation.model)
    assert {"divided by the realised number of rows", "divided by max(U, 8)"} <= set(controls)
    result = decomposability_selftest(federation.model, federation.clients[0].train_segments, config)
    assert result.passed and result.controls_detected == dict.fromkeys(controls, True)


def test_the_selftest_compares_batches_of_the_plans_sizes_with_continued_rows(monkeypatch, tmp_path, small_dp_raw):
    """Its batches hold the plan's expected number of units and a larger one (about one
    standard deviation of Poisson sampling above it), pairs of them with a trajectory that
    continues in an extra row where the client has one (with 700 trajectories; with 610 none
    is longer than a row); the recorded sizes are the plan's, whatever the client holds."""
    import fedskill.dp_selftest as dp_selftest

    records, real = [], dp_selftest.unit_gradients
    for n_trajectories in (610, 700):
        raw = {
            **small_dp_raw,
            "data": {"n_trajectories": n_trajectories},
            "dp": {**small_dp_raw["dp"], "public_units": 150},
        }
        config = config_from_dict(raw)
        federation = build_federation(config)
        batches = []

        def spy(model, loss_config, batch, losses=None):
            batches.append(batch)
            return real(model, loss_config, batch, losses)

        monkeypatch.setattr(dp_selftest, "unit_gradients", spy)
        result = decomposability_selftest(federation.model, federation.clients[0].train_segments, config)
        expected = training_plan(config).expected_batch_units  # 32
        assert {batch.n_units for batch in batches} == {32, 32 + math.ceil(math.sqrt(expected))}
        segments = federation.clients[0].train_segments
        if n_trajectories == 700:  # one trajectory longer than the trainer's rows: in both batches of a pair
            assert np.diff(segments.unit_offsets).max() > segments.typical_row_width
            pairs = zip(batches[0 : 2 * TRIALS : 2], batches[1 : 2 * TRIALS : 2])  # the DP loss's
            assert any(len(first.continues) and len(second.continues) for first, second in pairs)
        records.append(asdict(selftest_record(result)))
    assert records[0]["companion_sizes"] == records[1]["companion_sizes"] == [31, 37]
    assert records[0]["units_compared"] == records[1]["units_compared"]


def test_the_selftest_passes_the_dp_loss_and_records_no_data_statistic(small_dp_raw):
    config = config_from_dict(small_dp_raw)
    federation = build_federation(config)
    result = decomposability_selftest(federation.model, federation.clients[0].train_segments, config)
    assert not isinstance(result, tuple), "the self-test returns a typed result, not free text"
    assert result.passed and result.controls_detected and all(result.controls_detected.values())
    entry = asdict(selftest_record(result))
    assert set(entry) == {
        "passed",
        "relative_change",
        "tolerance",
        "companion_sizes",
        "units_compared",
        "controls_detected",
    }
    assert len(set(entry["companion_sizes"])) == 2  # companion sets of different sizes
    assert not re.search(r"trajectory \d|segment \d|entry", json.dumps(entry))


def test_round_reports_carry_no_client_loss():
    assert "mean_loss" not in {f.name for f in fields(RoundReport)}


def test_hard_selection_with_dp_is_a_config_error():
    with pytest.raises(ConfigError, match="hard_selection"):
        config_from_dict({"model": {"hard_selection": True}, "dp": {"epsilon": 8.0}})


def test_one_client_with_secure_aggregation_is_a_config_error():
    with pytest.raises(ConfigError, match="federation.clients"):
        config_from_dict({"federation": {"clients": 1}})
    config_from_dict({"federation": {"clients": 1}, "secagg": {"enabled": False}})  # plaintext: allowed
