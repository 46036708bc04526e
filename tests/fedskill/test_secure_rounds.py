"""Secure rounds: equal to the plaintext reference, nothing individual in the server view,
and training that survives dropouts."""

import base64
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from audit.ledger import read_entries
from fedskill.config import config_from_dict
from fedskill.run_dir import prepare_run_dir
from fedskill.train import train
from privacy.secagg import SecureAggregator

SMALL = {
    "data": {"n_trajectories": 600},
    "model": {"prototypes": 6},
    "federation": {"clients": 3, "rounds": 3, "local_epochs": 1, "batch_size": 64, "clusters": 6},
}


def _config(federation=None, secagg=None):
    raw = {k: dict(v) for k, v in SMALL.items()}
    raw["federation"].update(federation or {})
    raw["secagg"] = dict(secagg or {})
    return config_from_dict(raw)


def _checkpoints(run_dir: Path) -> list[dict]:
    """Each round's checkpoint: the server's tensors, with every site's own prototypes (from
    its directory) stacked in client order as ``site_prototypes``."""
    rounds = []
    for path in sorted((run_dir / "checkpoints").glob("*.pt")):
        sites = sorted((run_dir / "clients").glob(f"*/checkpoints/{path.name}"), key=lambda p: int(p.parts[-3]))
        own = [torch.load(site, weights_only=True)["prototypes"] for site in sites]
        rounds.append({**torch.load(path, weights_only=True), "site_prototypes": torch.stack(own)})
    return rounds


@pytest.mark.parametrize("clustering", ["kmeans", "gmm"])
@pytest.mark.slow
def test_secure_run_equals_plaintext_run_round_by_round(tmp_path, clustering):
    plain = _config({"clustering": clustering}, {"enabled": False})
    secure = _config({"clustering": clustering})
    train(plain, prepare_run_dir(plain, tmp_path / "plain"), progress=False)
    train(secure, prepare_run_dir(secure, tmp_path / "secure"), progress=False)
    rounds = list(zip(_checkpoints(tmp_path / "plain"), _checkpoints(tmp_path / "secure")))
    assert len(rounds) == 3
    # The 64-bit encoding of 3 clients' values in [-1e6, 1e6] rounds each sum to 2^-41
    # per coordinate; training amplifies that a little, far below anything meaningful.
    for a, b in rounds:
        for key in ("shared", "centroids", "site_prototypes"):
            np.testing.assert_allclose(a[key].numpy(), b[key].numpy(), rtol=0, atol=1e-7, err_msg=key)
    secure_avg = json.loads((tmp_path / "secure" / "metrics.json").read_text())["average"]
    plain_avg = json.loads((tmp_path / "plain" / "metrics.json").read_text())["average"]
    for kind in ("global", "local"):
        assert secure_avg[kind] == pytest.approx(plain_avg[kind], abs=1e-6)


@pytest.mark.slow
def test_server_view_holds_no_individual_upload_prototype_or_membership(tmp_path, monkeypatch):
    uploads: list[np.ndarray] = []
    original = SecureAggregator.aggregate

    def spy(self, inputs, *, purpose):  # test-only: what each client put in
        uploads.extend(np.asarray(v, dtype=np.float64) for v in inputs.values())
        return original(self, inputs, purpose=purpose)

    monkeypatch.setattr(SecureAggregator, "aggregate", spy)
    config = _config()
    run = prepare_run_dir(config, tmp_path / "run")
    train(config, run, progress=False)
    prototypes = [np.load(p)["prototypes"] for p in sorted((run / "clients").glob("*/projection.npz"))]
    final = _checkpoints(run)[-1]["site_prototypes"].numpy()

    views = [json.loads(p.read_text()) for p in sorted((run / "server_view").glob("*.json"))]
    assert views and all("plaintext" not in v for v in views)
    sums = [np.asarray(v["decoded_sum"]) for v in views]
    payloads = b"".join(base64.b64decode(m["bytes"]) for v in views for m in v["messages"])
    for upload in uploads:
        for s in sums:
            if s.shape == upload.shape:
                assert np.abs(s - upload).max() > 1e-3, "a decoded sum equals one client's upload"
        assert upload[:4].tobytes() not in payloads
    for secret in [*prototypes, *final]:
        for row in np.atleast_2d(secret):
            assert row.tobytes() not in payloads and row.astype(np.float32).tobytes() not in payloads
            for s in sums:
                windows = np.lib.stride_tricks.sliding_window_view(s, len(row))
                assert np.abs(windows - row).max(axis=1).min() > 1e-6
    # Memberships never leave a client: no message type carries one, and the only
    # client-to-server vectors are MaskedInput ring elements.
    types = {m["type"] for v in views for m in v["messages"]}
    assert types <= {"AdvertiseKeys", "EncryptedShares", "MaskedInput", "ListSignature", "UnmaskResponse"}


@pytest.mark.slow
def test_training_with_dropouts_over_ten_clients_finishes_and_logs_inclusion(tmp_path):
    config = config_from_dict(
        {
            **SMALL,
            "data": {"n_trajectories": 1000},
            "federation": {**SMALL["federation"], "clients": 10, "rounds": 4, "dropout_rate": 0.3},
        }
    )
    run = prepare_run_dir(config, tmp_path / "run")
    metrics = train(config, run, progress=False)
    entries = list(read_entries(run / "ledger.jsonl"))
    rounds = [e for e in entries if e["kind"] == "round"]
    assert [e["round"] for e in rounds] == [1, 2, 3, 4]
    assert any(0 < len(e["included"]) < 10 for e in rounds), "no client dropped at rate 0.3"
    dropped_stages = {
        stage for e in entries if e["kind"] == "secagg_instance" for stage, ids in e["dropouts"].items() if ids
    }
    assert dropped_stages, "dropouts must show in the ledger by stage"
    assert set(metrics["clients"]) == {str(i) for i in range(10)}
    # Each client's participation log (its own directory) holds the survivor set of every
    # instance it answered Unmask for: a resumed run cannot unmask another one.
    for entry in (e for e in entries if e["kind"] == "secagg_instance"):
        for client in entry["participants"]["unmask"]:
            log = json.loads((run / "clients" / str(client) / "secagg_participation.json").read_text())
            assert log["purposes"][entry["purpose"]] == entry["included"]


@pytest.mark.slow
def test_rounds_below_threshold_are_skipped_from_the_last_good_state(tmp_path):
    config = config_from_dict(
        {**SMALL, "federation": {**SMALL["federation"], "clients": 4, "rounds": 3, "dropout_rate": 0.95}}
    )
    run = prepare_run_dir(config, tmp_path / "run")
    train(config, run, progress=False)
    rounds = [e for e in read_entries(run / "ledger.jsonl") if e["kind"] == "round"]
    assert len(rounds) == 3 and any(e["skipped"] for e in rounds)
    checkpoints = _checkpoints(run)
    assert [int(c["rounds_done"]) for c in checkpoints] == [1, 2, 3]
    for before, after, entry in zip([None, *checkpoints], checkpoints, rounds):
        if entry["skipped"] and before is not None:
            assert torch.equal(before["shared"], after["shared"])
            assert torch.equal(before["site_prototypes"], after["site_prototypes"])
