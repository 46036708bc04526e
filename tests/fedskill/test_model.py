"""The model kinds: FedSkill and the paper's baselines bc and convbc, each federated through
the same round, secure aggregation, DP-SGD path and metrics; GAIL through the same round too."""

import base64
import json
from typing import get_args

import numpy as np
import pytest
import torch
import yaml

from audit.ledger import read_entries
from audit.schema import MODEL_KINDS_WITH_PROTOTYPES
from fedskill.config import ModelConfig, ModelKind, config_from_dict
from fedskill.federation_builder import build_federation
from fedskill.model import MODEL_KINDS, BCModel, ConvBCModel, FedSkillModel, build_model
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train
from fedskill.weights import shared_parameters
from privacy.secagg import SecureAggregator

BASELINES = ("bc", "convbc")
# The kinds whose small secure grid-world run the tests below share: GAIL's too
# (tests/fedskill/test_gail_acil.py has its own parts, and ACIL's sepsis run).
SECURE_RUN_KINDS = (*BASELINES, "gail")
WINDOW, STATE_DIM, N_ACTIONS = 5, 3, 4


def test_the_config_names_exactly_the_registered_model_kinds_and_the_audit_knows_which_have_prototypes():
    assert set(get_args(ModelKind)) == set(MODEL_KINDS)
    assert {kind for kind, model in MODEL_KINDS.items() if model.has_prototypes} == set(MODEL_KINDS_WITH_PROTOTYPES)
    assert config_from_dict({}).model.kind == "fedskill"


def _model(kind: str, **settings) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(ModelConfig(kind=kind, dim=6, hidden=16, **settings), WINDOW, STATE_DIM, N_ACTIONS)


def test_bc_is_the_policy_mlp_on_the_current_state_alone():
    model = _model("bc", activation="tanh")
    assert isinstance(model, BCModel) and model.prototypes is None
    assert [type(layer).__name__ for layer in model.policy] == ["Linear", "Tanh", "Linear", "Tanh", "Linear"]
    assert [tuple(p.shape) for p in model.parameters()] == [(16, 3), (16,), (16, 16), (16,), (4, 16), (4,)]
    windows = torch.randn(7, WINDOW, STATE_DIM)
    earlier_changed = windows.clone()
    earlier_changed[:, :-1] += 1.0
    assert torch.equal(model(windows).logits, model(earlier_changed).logits)
    current_changed = windows.clone()
    current_changed[:, -1] += 1.0
    assert not torch.equal(model(windows).logits, model(current_changed).logits)


def test_convbc_is_fedskill_without_the_prototype_layer():
    """The same encoder and policy, parameter for parameter; the policy's context is the
    segment's own representation r, so the logits follow the whole window."""
    fedskill, convbc = _model("fedskill", prototypes=5), _model("convbc")
    assert isinstance(fedskill, FedSkillModel) and isinstance(convbc, ConvBCModel) and convbc.prototypes is None
    assert [(n, p.shape) for n, p in fedskill.named_parameters() if not n.startswith("prototype_layer.")] == [
        (n, p.shape) for n, p in convbc.named_parameters()
    ]
    assert len(shared_parameters(convbc)) == len(list(convbc.parameters()))  # every weight is averaged
    windows = torch.randn(7, WINDOW, STATE_DIM)
    output = convbc(windows)
    assert output.distance is None and output.similarity is None
    expected = convbc.policy(convbc.encoder(windows), windows[:, -1])
    assert torch.equal(output.logits, expected) and torch.equal(output.representation, convbc.encoder(windows))
    earlier_changed = windows.clone()
    earlier_changed[:, 0] += 1.0
    assert not torch.equal(output.logits, convbc(earlier_changed).logits)


def test_a_model_without_prototypes_loads_none_and_refuses_prototypes():
    model = _model("bc")
    model.load_prototypes(None)
    assert model.trained_prototypes() is None
    with pytest.raises(ValueError, match="BCModel has no prototypes to load"):
        model.load_prototypes(np.zeros((2, 6)))


# --- federated runs ----------------------------------------------------------------------

# 300 trajectories: 60 training and 20 test trajectories per client; 3 secure rounds.
SMALL = {
    "data": {"n_trajectories": 300},
    "federation": {"clients": 3, "rounds": 3, "local_epochs": 2, "batch_size": 64},
}


def _raw(kind: str) -> dict:
    return {**SMALL, "model": {"kind": kind}}


@pytest.fixture(scope="module", params=SECURE_RUN_KINDS)
def secure_run(request, tmp_path_factory):
    """(kind, run directory, metrics, every upload given to secure aggregation) of a small
    secure run of each baseline. Read it only."""
    kind = request.param
    uploads: list[np.ndarray] = []
    original = SecureAggregator.aggregate

    def spy(self, inputs, *, purpose):  # test-only: what each client put in
        uploads.extend(np.asarray(v, dtype=np.float64) for v in inputs.values())
        return original(self, inputs, purpose=purpose)

    config = config_from_dict(_raw(kind))
    run = prepare_run_dir(config, tmp_path_factory.mktemp(kind) / "run")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(SecureAggregator, "aggregate", spy)
        metrics = train(config, run, progress=False)
    return kind, run, metrics, uploads


@pytest.mark.slow
def test_a_baseline_learns_beyond_the_majority_action(secure_run):
    """Each client's local test Jaccard beats predicting its training majority action on the
    same test steps (whose Jaccard is that action's share of them)."""
    kind, _, metrics, _ = secure_run
    federation = build_federation(config_from_dict(_raw(kind)))
    for client in federation.clients:
        majority = np.bincount(np.concatenate([t.actions for t in client.train_trajectories])).argmax()
        evaluated = federation.source.metadata.evaluated(client.test_trajectories)
        test_actions = np.concatenate([t.actions for t in evaluated])
        local = metrics["clients"][str(client.id)]["local"]
        assert local["jaccard"] > np.mean(test_actions == majority) + 0.05, (kind, client.id)
        assert local == metrics["clients"][str(client.id)]["global"]  # no projection: one model
    assert metrics["average"]["local"]["mi_auc"] > 0.65


@pytest.mark.slow
def test_a_baseline_uploads_only_masked_weights_and_has_no_prototype_step(secure_run):
    kind, run, metrics, uploads = secure_run
    entries = list(read_entries(run / "ledger.jsonl"))
    instances = [e for e in entries if e["kind"] == "secagg_instance"]
    # One aggregation per round, of the weights: no clustering, no averaged prototypes.
    assert [e["purpose"] for e in instances] == [f"round{r}/weights" for r in (1, 2, 3)]
    assert not [e for e in entries if e["kind"] in ("projection", "plaintext_instance")]
    views = [json.loads(p.read_text()) for p in sorted((run / "server_view").glob("*.json"))]
    assert len(views) == 3 and all("plaintext" not in v for v in views)
    assert len(uploads) == 9
    payloads = b"".join(base64.b64decode(m["bytes"]) for v in views for m in v["messages"])
    sums = [np.asarray(v["decoded_sum"]) for v in views]
    for upload in uploads:
        for s in sums:
            assert np.abs(s - upload).max() > 1e-3, "a decoded sum equals one client's upload"
        assert upload[:4].tobytes() not in payloads and upload[:4].astype(np.float32).tobytes() not in payloads
    assert {m["type"] for v in views for m in v["messages"]} <= {
        "AdvertiseKeys",
        "EncryptedShares",
        "MaskedInput",
        "ListSignature",
        "UnmaskResponse",
    }
    for client in range(3):  # nothing projected, nothing drawn
        assert sorted(p.name for p in (run / "clients" / str(client)).iterdir()) == [
            "secagg_participation.json",
            "training_curves.jsonl",
        ]
        assert "prototypes" not in metrics["clients"][str(client)]
    checkpoint = torch.load(run / "checkpoints" / "round_0003.pt", weights_only=True)
    assert sorted(checkpoint) == ["rounds_done", "shared"]


@pytest.mark.slow
def test_a_baseline_run_passes_the_audit_and_reports_but_cannot_be_explained(secure_run, run_cli):
    kind, run, _, _ = secure_run
    audit = run_cli("audit", run)
    assert audit.returncode == 0, audit.stdout
    (projection,) = [line for line in audit.stdout.splitlines() if " 3 projection " in line]
    assert projection == (
        f"PASS  3 projection  not applicable: the run's model ({kind}, model.kind in run_start's config) has no "
        "prototypes, so no client projected anything and there are no projected vectors to search for"
    )
    report = run_cli("report", run)
    assert report.returncode == 0 and f"The run's model ({kind}) has no prototypes" in report.stdout
    explain = run_cli("explain", run, "--client", 0)
    assert (explain.returncode, explain.stdout) == (2, "")
    assert explain.stderr == (
        f"error: {run} holds a model.kind {kind} run: that model has no prototypes, and an explanation shows a "
        "site's projected prototypes (only a fedskill run can be explained)\n"
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    ("kind", "algorithm"),
    [
        ("bc", "fedavg"),
        ("convbc", "fedprox"),
        ("gail", "fedprox"),
        pytest.param("acil", "fedavg", marks=pytest.mark.needs_mdp),
    ],
)
@pytest.mark.usefixtures("one_thread")
def test_a_dp_baseline_run_spends_at_most_its_epsilon_and_passes_the_audit(kind, algorithm, run_cli, tmp_path):
    """--model and --epsilon 8 through the CLI: DP-SGD on the per-trajectory term that reads
    the data (bc, convbc: the imitation loss; gail: the discriminator's expert term; acil:
    that on the positive trajectories and its cooperative discriminator's on the negative
    ones, on sepsis, the source with negatives), the self-test with the control that
    applies, and the same accounting as FedSkill's; with FedAvg there is no data-independent
    term for bc, with FedProx its proximal term (and for gail and acil the discriminators'
    terms on their rollouts)."""
    sepsis = {"source": "sepsis", "segment_length": 4, "sepsis": {"n_trajectories": 610}}
    path = tmp_path / "c.yaml"
    path.write_text(
        yaml.safe_dump(
            {
                "data": sepsis if kind == "acil" else {"n_trajectories": 610},
                "federation": {"clients": 3, "rounds": 2, "local_epochs": 1, "batch_size": 64, "algorithm": algorithm},
                "dp": {"epsilon": 8.0, "expected_batch_units": 32.0},  # the sampling rate needs an epsilon
            }
        )
    )
    run = tmp_path / "run"
    result = run_cli("train", "--config", path, "--model", kind, "--epsilon", 8, "--out", run, "--no-progress")
    assert result.returncode == 0, result.stderr
    assert f"\nmodel: {kind} (no prototypes, no projection: each client's local model is the global one)\n" in (
        result.stdout
    )
    assert yaml.safe_load((run / "config.yaml").read_text())["model"]["kind"] == kind
    metrics = json.loads((run / "metrics.json").read_text())
    for spent in metrics["privacy"].values():
        assert 0.9 * 8 <= spent["epsilon"] <= 8
    entries = list(read_entries(run / "ledger.jsonl"))
    (selftest,) = [e for e in entries if e["kind"] == "decomposability_selftest"]
    assert selftest["passed"] and selftest["controls_detected"] == dict.fromkeys(
        ("divided by the realised batch size", "divided by the realised number of rows", "divided by max(U, 8)"), True
    )
    assert {e["client"] for e in entries if e["kind"] == "dp_round" and e["steps"] > 0} == {0, 1, 2}
    audit = run_cli("audit", run)
    assert audit.returncode == 0, audit.stdout
    assert "PASS  2 epsilon" in audit.stdout and "PASS  5 selftest" in audit.stdout


@pytest.mark.slow
@pytest.mark.parametrize("kind", BASELINES)
def test_an_interrupted_baseline_run_resumes_to_the_uninterrupted_result(
    kind, run_cli, tmp_path, train_interrupted_after_first_round
):
    """Its checkpoints hold the weights alone, and resuming from one gives the same run."""
    config = config_from_dict({**_raw(kind), "secagg": {"enabled": False}})
    straight = train(config, prepare_run_dir(config, tmp_path / "a"), progress=False)
    interrupted = prepare_run_dir(config, tmp_path / "b")
    train_interrupted_after_first_round(config, interrupted)
    assert run_cli("train", "--resume", interrupted, "--no-progress").returncode == 0
    assert json.loads((interrupted / "metrics.json").read_text()) == straight
    a, b = (torch.load(run / "checkpoints/round_0003.pt", weights_only=True) for run in (tmp_path / "a", interrupted))
    assert sorted(a) == ["rounds_done", "shared"] and torch.equal(a["shared"], b["shared"])


def test_an_unknown_model_kind_is_a_one_line_error_and_writes_nothing(run_cli, tmp_path):
    result = run_cli("train", "--model", "airl", "--out", tmp_path / "run", "--no-progress")
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr == "error: command line: --model must be one of fedskill, bc, convbc, gail, acil, got 'airl'\n"
    assert not (tmp_path / "run").exists()
    path = tmp_path / "c.yaml"
    path.write_text("model: {kind: dagger}\n")
    result = run_cli("train", "--config", path, "--out", tmp_path / "run", "--no-progress")
    assert result.returncode == 2
    kinds = "fedskill, bc, convbc, gail, acil"
    assert result.stderr == f"error: {path}: 'model.kind' must be one of {kinds}, got 'dagger'\n"


def test_resume_refuses_a_model_flag(run_cli, tmp_path):
    result = run_cli("train", "--resume", tmp_path, "--model", "bc")
    assert result.returncode == 2
    assert result.stderr == "error: --resume takes the run's own config; drop the other options\n"
