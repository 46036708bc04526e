"""End-to-end plaintext federation on a small grid-world: learning, resume, run directory."""

import dataclasses
import importlib.metadata
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import fedskill
from audit.ledger import read_entries
from fedskill.cli import main
from fedskill.config import SOURCE_KEYS, ConfigError, config_from_dict
from fedskill.data.sepsis import ACTION_SPACES, SurvivorPolicyReference, shipped_mdp
from fedskill.data.source import SOURCES
from fedskill.data.splits import mean_action_label, split_trajectories
from fedskill.data.types import DIED, SURVIVED, SourceData, SourceMetadata, Trajectory
from fedskill.federation_builder import build_federation, client_trajectories, load_source
from fedskill.metrics import action_metrics, mean_metrics
from fedskill.rounds.checkpoints import load_latest_checkpoint
from fedskill.run_dir import prepare_run_dir
from fedskill.summary import format_table
from fedskill.train import train

needs_mdp = pytest.mark.needs_mdp  # skipped without the MDP (conftest.py)

SMALL = {
    "data": {"n_trajectories": 600},
    "model": {"prototypes": 6},
    "federation": {"clients": 3, "rounds": 3, "local_epochs": 2, "batch_size": 64, "clusters": 6},
}


def _config(**federation):
    raw = {k: dict(v) for k, v in SMALL.items()}
    raw["federation"].update(federation)
    return config_from_dict(raw)


def _final_checkpoint(run_dir: Path) -> dict:
    return torch.load(sorted((run_dir / "checkpoints").glob("round_*.pt"))[-1], weights_only=True)


@pytest.mark.slow
def test_short_federated_run_beats_the_majority_action(tmp_path):
    config = _config()
    metrics = train(config, prepare_run_dir(config, tmp_path / "run"), progress=False)
    # The majority-action baseline's Jaccard is the frequency of the most common action.
    from fedskill.data.gridworld import generate_gridworld
    from fedskill.data.splits import split_trajectories

    _, _, test = split_trajectories(generate_gridworld(600), seed=0)
    actions = np.concatenate([t.actions for t in test])
    majority = np.bincount(actions).max() / len(actions)
    assert metrics["average"]["global"]["jaccard"] > majority + 0.1
    assert metrics["average"]["global"]["mi_auc"] > 0.6
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved == metrics
    assert set(saved) == {"average", "clients", "oracle", "window_bayes"}
    assert set(saved["clients"]) == {"0", "1", "2"}
    for rows in saved["clients"].values():
        counts = rows["prototypes"]
        assert counts["k"] == 6 and 1 <= counts["used"] <= counts["distinct"] <= 6
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == [
        "round_0001.pt",
        "round_0002.pt",
        "round_0003.pt",
    ]
    _assert_rounds_counted_from_one(tmp_path / "run", rounds=3)


def _assert_rounds_counted_from_one(run_dir: Path, rounds: int) -> None:
    """The ledger numbers rounds 1..R, as the progress bar and the checkpoints do, and
    run_start records the software that ran."""
    entries = list(read_entries(run_dir / "ledger.jsonl"))
    assert [e["round"] for e in entries if e["kind"] == "round"] == list(range(1, rounds + 1))
    instances = [e for e in entries if e["kind"] == "secagg_instance"]
    assert {e["round"] for e in instances} == set(range(1, rounds + 1))
    assert all(e["purpose"].startswith(f"round{e['round']}/") for e in instances)
    assert {e["after_round"] for e in entries if e["kind"] == "projection"} == {rounds}
    start = entries[0]
    assert start["software_version"] == importlib.metadata.version("fedskill-secure")
    package = Path(fedskill.__file__).parent  # the checkout that trained, wherever the tests are
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=package, capture_output=True, text=True)
    assert start["git_commit"] == head.stdout.strip()


@pytest.mark.parametrize("aggregation", ["cluster", "average"])
@pytest.mark.slow
def test_interrupted_and_resumed_run_equals_uninterrupted(tmp_path, aggregation, train_interrupted_after_first_round):
    config = _config(prototype_aggregation=aggregation)
    straight = train(config, prepare_run_dir(config, tmp_path / "a"), progress=False)
    interrupted = prepare_run_dir(config, tmp_path / "b")
    train_interrupted_after_first_round(config, interrupted)
    assert not (interrupted / "metrics.json").exists()
    assert main(["train", "--resume", str(interrupted), "--no-progress"]) == 0
    resumed = json.loads((interrupted / "metrics.json").read_text())
    assert resumed == straight
    a, b = _final_checkpoint(tmp_path / "a"), _final_checkpoint(interrupted)
    for key in a:
        assert torch.equal(a[key], b[key]), key


# --- checkpoints: the server's and each site's ------------------------------------------

TINY_RESUMABLE = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": 4},
    "federation": {"clients": 3, "rounds": 3, "local_epochs": 1, "batch_size": 64, "clusters": 4},
    "secagg": {"enabled": False},
}


class _Stop(Exception):
    pass


def _train_two_of_three_rounds(run: Path) -> Path:
    config = config_from_dict(TINY_RESUMABLE)
    prepare_run_dir(config, run)

    def stop(report) -> None:
        if report.round == 1:
            raise _Stop

    with pytest.raises(_Stop):
        train(config, run, progress=False, on_round=stop)
    return run


def test_the_servers_checkpoint_holds_no_site_state_and_each_site_holds_its_own(tmp_path, one_thread):
    run = _train_two_of_three_rounds(tmp_path / "run")
    server = torch.load(run / "checkpoints" / "round_0002.pt", weights_only=True)
    assert sorted(server) == ["centroids", "rounds_done", "shared"]
    federation = build_federation(config_from_dict(TINY_RESUMABLE))
    assert load_latest_checkpoint(run, federation) == []
    assert federation.server.rounds_done == 2
    np.testing.assert_array_equal(federation.server.shared, server["shared"].numpy())
    for client in federation.clients:
        own = torch.load(run / "clients" / str(client.id) / "checkpoints" / "round_0002.pt", weights_only=True)
        assert sorted(own) == ["prototypes", "rounds_done"] and int(own["rounds_done"]) == 2
        np.testing.assert_array_equal(client.prototypes, own["prototypes"].numpy())

    # A run directory from before the split: every site's prototypes in the server's file.
    legacy = tmp_path / "legacy"
    (legacy / "checkpoints").mkdir(parents=True)
    stacked = torch.from_numpy(np.stack([c.prototypes for c in federation.clients]))
    torch.save({**server, "client_prototypes": stacked}, legacy / "checkpoints" / "round_0002.pt")
    old = build_federation(config_from_dict(TINY_RESUMABLE))
    assert load_latest_checkpoint(legacy, old) == []
    for then, now in zip(old.clients, federation.clients):
        np.testing.assert_array_equal(then.prototypes, now.prototypes)


@pytest.mark.slow
def test_a_round_missing_a_sites_checkpoint_is_set_aside_and_redone(tmp_path, capsys, one_thread):
    config = config_from_dict(TINY_RESUMABLE)
    straight = train(config, prepare_run_dir(config, tmp_path / "straight"), progress=False)
    run = _train_two_of_three_rounds(tmp_path / "run")
    (run / "clients" / "1" / "checkpoints" / "round_0002.pt").unlink()
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    out, err = capsys.readouterr()
    server = run / "checkpoints" / "round_0002.pt"
    assert err == (
        f"warning: {server} is damaged (client 1's checkpoint clients/1/checkpoints/round_0002.pt is missing); "
        "moved it aside to round_0002.pt.damaged\n"
    )
    assert f"resuming {run} after round 1 of 3" in out.splitlines()
    assert json.loads((run / "metrics.json").read_text()) == straight
    for client in range(3):
        a, b = (
            torch.load(r / "clients" / str(client) / "checkpoints" / "round_0003.pt", weights_only=True)
            for r in (tmp_path / "straight", run)
        )
        assert torch.equal(a["prototypes"], b["prototypes"])


# --- data sources ----------------------------------------------------------------------

# A tiny plaintext grid-world run with every data setting off its default, so that each
# must reach the source. GRIDWORLD_METRICS is its metrics.json as trained by the code
# before the data sources were wired in (commit a75d9c9), in one torch thread.
TINY_GRIDWORLD = {
    "seed": 1,
    "data": {"n_trajectories": 150, "seed": 5, "exploration": 0.1, "segment_length": 6},
    "model": {"prototypes": 4},
    "federation": {"clients": 3, "rounds": 2, "local_epochs": 1, "batch_size": 64, "clusters": 4},
    "secagg": {"enabled": False},
}
GRIDWORLD_METRICS = {
    "average": {
        "global": {"jaccard": 0.43623236331569665, "mi_auc": 0.7524836861766194, "ma_auc": 0.6948085537548567},
        "local": {"jaccard": 0.4191477756492124, "mi_auc": 0.7527787617118457, "ma_auc": 0.6942232759796826},
    },
    "clients": {
        "0": {
            "global": {"jaccard": 0.42328042328042326, "mi_auc": 0.7460364118212444, "ma_auc": 0.7452153311396766},
            "local": {"jaccard": 0.4074074074074074, "mi_auc": 0.7481126881479614, "ma_auc": 0.7427376107970548},
            "prototypes": {"k": 4, "distinct": 4, "used": 4},
        },
        "1": {
            "global": {"jaccard": 0.5, "mi_auc": 0.7927731536530584, "ma_auc": 0.785194137805664},
            "local": {"jaccard": 0.5114942528735632, "mi_auc": 0.796076099881094, "ma_auc": 0.7847859893631309},
            "prototypes": {"k": 4, "distinct": 4, "used": 4},
        },
        "2": {
            "global": {"jaccard": 0.3854166666666667, "mi_auc": 0.7186414930555557, "ma_auc": 0.5540161923192294},
            "local": {"jaccard": 0.3385416666666667, "mi_auc": 0.7141474971064815, "ma_auc": 0.5551462277788618},
            "prototypes": {"k": 4, "distinct": 4, "used": 4},
        },
    },
    "oracle": {"jaccard": 0.9212915450343612, "mi_auc": 0.947527696689574, "ma_auc": 0.9355297307089203},
    "window_bayes": {"jaccard": 0.8835351669403394, "mi_auc": 0.9417817733173441, "ma_auc": 0.9300486705402231},
}


def _without_data(metrics: dict) -> dict:
    """``metrics`` without each client's ``data`` block (which metrics.json gained later)."""
    clients = {c: {key: row for key, row in rows.items() if key != "data"} for c, rows in metrics["clients"].items()}
    return {**metrics, "clients": clients}


def test_the_grid_world_trains_bit_for_bit_as_before_the_sources(tmp_path, one_thread):
    config = config_from_dict(TINY_GRIDWORLD)
    metrics = train(config, prepare_run_dir(config, tmp_path / "run"), progress=False)
    assert _without_data(metrics) == GRIDWORLD_METRICS
    written = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert written == metrics
    assert json.dumps(_without_data(written), indent=2) == json.dumps(GRIDWORLD_METRICS, indent=2)
    # The default partition: 150 trajectories, 90 for training and 30 for test, in equal thirds.
    for rows in metrics["clients"].values():
        data = rows["data"]
        assert (data["train_trajectories"], data["test_trajectories"]) == (30, 10)
        assert len(data["action_share"]) == 4 and sum(data["action_share"]) == pytest.approx(1.0)


TWO_SITES = SourceMetadata(
    feature_names=("a", "b", "c"),
    action_names=("first", "second", "third"),
    ordinal_actions=False,
    segment_length=3,
    evaluation_subset="all",
)


class LargestFeature:
    """The exact reference of ``TwoSites``: its action is the index of the step's largest feature."""

    name = "largest_feature"

    def predict(self, trajectories, window_length):
        return np.eye(3)[np.concatenate([t.states for t in trajectories]).argmax(1)]


@dataclasses.dataclass(frozen=True)
class TwoSites:
    """Trajectories that two hospitals hold (as one file each would give): site 0 has every
    third one, site 1 the rest."""

    n_trajectories: int = 90

    def check_available(self) -> None:
        pass

    def load(self, seed: int) -> SourceData:
        rng = np.random.default_rng(seed)
        trajectories = []
        for i in range(self.n_trajectories):
            states = rng.normal(size=(int(rng.integers(2, 9)), 3)).astype(np.float32)
            trajectories.append(Trajectory(i, states, states.argmax(1), site=int(i % 3 != 0)))
        return SourceData(tuple(trajectories), TWO_SITES, (LargestFeature(),))


@pytest.fixture
def two_sites(monkeypatch):
    """A config whose data.source is TwoSites, registered for this test only; ``clients``
    and ``federation`` settings as keywords."""
    monkeypatch.setitem(SOURCES, "two_sites", TwoSites)
    monkeypatch.setitem(SOURCE_KEYS, "two_sites", ("n_trajectories",))

    def config(**federation):
        raw = {
            "data": {"n_trajectories": 90, "segment_length": 3},
            "model": {"prototypes": 4},
            "federation": {"clients": 2, "rounds": 1, "local_epochs": 1, "batch_size": 64, "clusters": 4, **federation},
            "secagg": {"enabled": False},
        }
        base = config_from_dict(raw)
        return dataclasses.replace(base, data=dataclasses.replace(base.data, source="two_sites"))

    return config


def test_a_source_that_assigns_sites_gives_each_client_its_sites_trajectories(two_sites):
    config = two_sites()
    source = TwoSites().load(config.data.seed)
    federation = build_federation(config)
    for site, client in enumerate(federation.clients):
        held = [t for t in source.trajectories if t.site == site]
        train_part, _, test_part = split_trajectories(held, seed=config.data.seed)
        assert [t.id for t in client.train_trajectories] == [t.id for t in train_part]
        assert [t.id for t in client.test_trajectories] == [t.id for t in test_part]
    assert [len(c.train_trajectories) for c in federation.clients] == [18, 36]  # 60% of 30 and of 60


def test_a_source_with_sites_needs_one_client_per_site(two_sites):
    with pytest.raises(
        ConfigError, match="^federation.clients 3: data.source two_sites assigns its trajectories to 2 "
    ):
        build_federation(two_sites(clients=3))


@pytest.mark.usefixtures("one_thread")
def test_any_sources_references_are_rows_of_the_metrics_under_their_names(two_sites, tmp_path):
    config = two_sites()
    metrics = train(config, prepare_run_dir(config, tmp_path / "run"), progress=False)
    assert set(metrics) == {"average", "clients", "largest_feature"}
    assert metrics["largest_feature"] == {"jaccard": 1.0, "mi_auc": 1.0, "ma_auc": 1.0}
    assert "largest_feature" in format_table(metrics, tmp_path, "fedskill")


# --- partitions -------------------------------------------------------------------------


def _dirichlet(**federation) -> dict:
    return {**TINY_GRIDWORLD, "federation": {**TINY_GRIDWORLD["federation"], "partition": "dirichlet", **federation}}


def test_a_dirichlet_partition_deals_the_same_split_in_skewed_shares():
    config = config_from_dict(_dirichlet())
    source = load_source(config)
    train_part, validation_part, test_part = split_trajectories(source.trajectories, seed=config.data.seed)
    parts = client_trajectories(source, config)
    for clients, whole in zip(zip(*parts), (train_part, validation_part, test_part)):
        assert all(clients)
        assert sorted(t.id for client in clients for t in client) == [t.id for t in whole]
    assert len({len(client_train) for client_train, _, _ in parts}) > 1  # sizes differ, unlike the iid thirds
    ids = [[[t.id for t in part] for part in client] for client in parts]
    assert [[[t.id for t in part] for part in client] for client in client_trajectories(source, config)] == ids

    # Each client's test part is drawn in its training part's shares of each mean-action bin.
    def bin_share(mine: list[Trajectory], whole: list[Trajectory], label: int) -> tuple[float, int]:
        in_bin = sum(mean_action_label(t) == label for t in whole)
        return sum(mean_action_label(t) == label for t in mine) / in_bin, in_bin

    for client_train, _, client_test in parts:
        for label in {mean_action_label(t) for t in train_part}:
            (in_train, n_train), (in_test, n_test) = (
                bin_share(client_train, train_part, label),
                bin_share(client_test, test_part, label),
            )
            assert abs(in_train - in_test) <= 1 / n_train + 1 / n_test  # each within 1/n of the share (rounding)


def test_dirichlet_is_refused_for_a_source_that_assigns_sites(two_sites):
    config = two_sites()
    config = dataclasses.replace(config, federation=dataclasses.replace(config.federation, partition="dirichlet"))
    with pytest.raises(
        ConfigError,
        match="^federation.partition dirichlet: data.source two_sites assigns its trajectories to 2 sites, "
        "and each site keeps its own; remove federation.partition to train on the sites$",
    ):
        build_federation(config)


def test_a_dirichlet_alpha_that_leaves_a_client_empty_is_a_one_line_error(run_cli, tmp_path):
    """The grid-world's trajectories fall in two mean-action bins: with a tiny alpha each bin
    goes to one client, and the third never gets a trajectory."""
    config = tmp_path / "c.yaml"
    config.write_text(yaml.safe_dump(_dirichlet(dirichlet_alpha=1e-3)))
    result = run_cli("train", "--config", config, "--out", tmp_path / "run", "--no-progress")
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr == (
        "error: federation.partition dirichlet: none of 100 draws of Dirichlet(0.001) shares gave each of the "
        "3 clients a training and a test trajectory; raise federation.dirichlet_alpha, or ask the source for "
        "more trajectories\n"
    )
    assert not (tmp_path / "run").exists()


@pytest.mark.usefixtures("one_thread")
def test_each_clients_data_is_in_its_metrics_and_not_in_the_servers_view(tmp_path):
    """A secure run: the server's files hold neither a client's counts nor its action share;
    of the counts it decodes only the sum, as the FedAvg weight of the weights' sum."""
    config = config_from_dict({**_dirichlet(rounds=1), "secagg": {"enabled": True}})
    run_dir = prepare_run_dir(config, tmp_path / "run")
    metrics = train(config, run_dir, progress=False)
    federation = build_federation(config)
    for client in federation.clients:
        data = metrics["clients"][str(client.id)]["data"]
        assert data["train_trajectories"] == len(client.train_trajectories)
        assert data["test_trajectories"] == len(client.test_trajectories)
        steps = np.concatenate([t.actions for t in client.train_trajectories])
        assert data["action_share"] == pytest.approx(np.bincount(steps, minlength=4) / len(steps))
    counts = [rows["data"]["train_trajectories"] for rows in metrics["clients"].values()]
    assert len(set(counts)) > 1
    views = [json.loads(path.read_text()) for path in sorted((run_dir / "server_view").glob("*.json"))]
    assert views and not any(key in json.dumps(view) for view in views for key in ("action_share", "_trajectories"))
    (weights,) = [view for view in views if view["purpose"].endswith("/weights")]
    assert weights["decoded_sum"][-1] == pytest.approx(sum(counts))  # the total only


def test_too_few_trajectories_for_the_clients_is_a_one_line_config_error(run_cli, tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("data: {n_trajectories: 10}\nmodel: {prototypes: 4}\nfederation: {clusters: 4}\n")
    result = run_cli("train", "--config", config, "--out", tmp_path / "run", "--no-progress")
    assert result.returncode == 2
    assert result.stderr == (
        "error: federation.clients 3: 10 trajectories give 2 test trajectories, fewer than one per client; "
        "ask the source for more\n"
    )


# A sepsis federation small enough for a test: 90 stays, 18 test stays for 3 clients.
TINY_SEPSIS = {
    "data": {"source": "sepsis", "segment_length": 4, "sepsis": {"n_trajectories": 90}},
    "model": {"prototypes": 4, "dim": 8},
    "federation": {"clients": 3, "rounds": 2, "local_epochs": 1, "batch_size": 64, "clusters": 4},
}


@needs_mdp
@pytest.mark.slow
@pytest.mark.usefixtures("one_thread")
def test_a_tiny_sepsis_run_is_scored_on_survivors_against_the_exact_references(run_cli, tmp_path):
    path = tmp_path / "sepsis.yaml"
    path.write_text(yaml.safe_dump(TINY_SEPSIS))
    result = run_cli("train", "--config", path, "--out", tmp_path / "run", "--no-progress")
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert set(metrics) == {"average", "clients", "oracle", "window_bayes"}
    # The two references coincide for sepsis, and are scored on the survivors only: the
    # survivor-conditioned policy refuses any other stay.
    assert metrics["oracle"] == metrics["window_bayes"]
    federation = build_federation(config_from_dict(TINY_SEPSIS))
    exact = SurvivorPolicyReference("exact", shipped_mdp(), ACTION_SPACES["iv"])
    per_client = []
    for client in federation.clients:
        survivors = [t for t in client.test_trajectories if t.outcome == SURVIVED]
        per_client.append(action_metrics(np.concatenate([t.actions for t in survivors]), exact.predict(survivors, 4)))
    assert metrics["oracle"] == mean_metrics(per_client)
    assert any(t.outcome == DIED for c in federation.clients for t in c.test_trajectories)
    assert any(t.outcome == DIED for c in federation.clients for t in c.train_trajectories)  # trained on
    # 47 features in, 5 IV-fluid levels out.
    assert federation.model.action_probabilities(torch.zeros(1, 4, 47)).shape == (1, 5)
    lines = result.stdout.splitlines()
    assert any(line.startswith("data: ") and "of 90 stays outlasted their record" in line for line in lines)
    assert [line.split()[0] for line in lines if line.startswith(("oracle ", "window-Bayes "))] == [
        "oracle",
        "window-Bayes",
    ]
    for client in range(3):
        assert (tmp_path / "run" / "clients" / str(client) / "prototypes.png").is_file()


@needs_mdp
def test_the_joint_sepsis_actions_give_a_model_of_25_actions():
    raw = {**TINY_SEPSIS, "data": {**TINY_SEPSIS["data"], "sepsis": {"n_trajectories": 90, "actions": "joint"}}}
    federation = build_federation(config_from_dict(raw))
    assert federation.model.action_probabilities(torch.zeros(1, 4, 47)).shape == (1, 25)
    assert federation.source.metadata.action_names[6] == "IV fluid level 1, vasopressor level 1"
