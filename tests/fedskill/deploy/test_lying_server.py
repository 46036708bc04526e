"""A lying server over Flower cannot read a site's upload: each site checks every instance
against what it agreed to, by itself, before it does anything for it (the apps' messages
carried in this process, ``in_process``; a refusal raises here, over Flower it is an error
reply and the site has dropped out of the instance)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from flwr.app import ConfigRecord

from audit.ledger import read_entries
from audit.schema import LEDGER_FILE, LedgerKind
from fedskill.config import config_from_dict
from fedskill.deploy.codec import (
    TRAIN_RECORD,
    array_bytes,
    bytes_array,
    encode_broadcast,
    encode_commit,
    encode_request,
)
from fedskill.deploy.launch import FlowerRun, prepare_flower_run
from fedskill.deploy.roster import RosterError, build_roster, write_roster
from fedskill.deploy.secagg_app import InstanceDriver, Opening, ServerSettings
from fedskill.deploy.secagg_site import RECORD, InstanceRefused
from fedskill.deploy.site_identity import init_site, public_entry_file
from fedskill.deploy.training import REQUEST, FlowerSites, upload_length
from fedskill.rounds.algorithm import run_round
from fedskill.rounds.messages import RoundBroadcast, Upload, UploadRequest
from fedskill.rounds.pending import PENDING_FILE
from fedskill.rounds.site import RoundOutOfOrder
from privacy.secagg.simulation import new_session

from .in_process import InProcessGrid, opened_sites, train_in_process

TINY = {
    "data": {"n_trajectories": 90},
    "model": {"prototypes": 4},
    "federation": {
        "clients": 3,
        "rounds": 2,
        "local_epochs": 1,
        "batch_size": 64,
        "clusters": 4,
        "alignment": "single",
    },
}


def _files(run: FlowerRun) -> dict[Path, bytes]:
    """Each site's ledger and round in progress, byte for byte."""
    return {path: path.read_bytes() for site in run.site_dirs for path in (site / LEDGER_FILE, site / PENDING_FILE)}


@pytest.fixture
def after_round_1(tmp_path, one_thread):
    """Round 1 of TINY run honestly over the apps' messages; its outcome not yet sent to the sites."""
    run = prepare_flower_run(config_from_dict(TINY), tmp_path / "flower")
    sites = opened_sites(run, InProcessGrid(run.site_dirs, run.roster))
    run_round(sites.server, sites, 0)
    return run, sites


def _reopen(sites: FlowerSites, purpose: str, clip: float | None = None) -> None:
    """The server opens round 1's instance again, under ``purpose`` (and another ``clip``)."""
    params = sites.config.secagg.params()
    if clip is not None:
        params = replace(params, clip=clip)
    assert sites.broadcast is not None
    request = UploadRequest(0, Upload.WEIGHTS_AND_KMEANS, centroids=sites.broadcast.centroids)
    session = new_session(params, sites.keys, upload_length(request, sites.config, sites.broadcast))
    settings = ServerSettings(sites.runtime_dir, sites.settings.roster, session.length, 60.0, 1.0, params)
    content = ConfigRecord(encode_broadcast(sites.broadcast, sites.config) | encode_request(request))
    InstanceDriver(sites.grid, session, settings).run(sites.nodes, purpose, Opening(REQUEST, {TRAIN_RECORD: content}))


@pytest.mark.parametrize("purpose", ["round1/weights+kmeans ", ""])
def test_a_rerun_under_another_purpose_is_refused_and_leaves_the_site_unchanged(after_round_1, purpose):
    run, sites = after_round_1
    before = _files(run)
    with pytest.raises(InstanceRefused, match="derives 'round1/weights\\+kmeans' from the round it is in"):
        _reopen(sites, purpose)
    assert _files(run) == before


def test_an_encoding_the_site_did_not_agree_to_is_refused(after_round_1):
    """The clip bisection: a server that chooses the clip learns from which instances clip."""
    run, sites = after_round_1
    before = _files(run)
    with pytest.raises(
        InstanceRefused, match="the instance's encoding is .* not the .* this site's secagg settings give"
    ):
        _reopen(sites, "round1/weights+kmeans", clip=0.001)
    assert _files(run) == before


def test_a_roster_the_server_edited_is_refused_by_every_site_before_it_trains(tmp_path, one_thread):
    run = prepare_flower_run(config_from_dict(TINY), tmp_path / "flower")
    impostor = init_site(tmp_path / "impostor", tmp_path, name="site-0").path
    run.roster.unlink()
    write_roster(
        build_roster([public_entry_file(impostor)] + [public_entry_file(s) for s in run.site_dirs[1:]]), run.roster
    )
    with pytest.raises(RosterError, match="not this roster"):
        train_in_process(run)
    assert not any((site / LEDGER_FILE).exists() for site in run.site_dirs)


def test_a_sites_replies_hold_only_protocol_messages(tmp_path, one_thread):
    """No count, timing or diagnostic computed from a site's data: every reply of a 2-round
    run is the protocol's message, or empty (the finish message's, a site with nothing to upload)."""
    run = prepare_flower_run(config_from_dict(TINY), tmp_path / "flower")
    grid = train_in_process(run)
    assert len(grid.replies) == 3 * (5 * TINY["federation"]["rounds"] + 1)
    for reply in grid.replies:
        content = reply.content
        assert not content.array_records and not content.metric_records
        records = dict(content.config_records)
        if RECORD in records:
            assert set(records) == {RECORD} and set(records[RECORD]) == {"message"}
            assert isinstance(records[RECORD]["message"], bytes)
        else:
            assert records == {TRAIN_RECORD: ConfigRecord({})}
    assert np.all([reply.has_error() is False for reply in grid.replies])


def _train_message(sites: FlowerSites, round_index: int) -> None:
    """The server opens round ``round_index`` (from 0) with the outcome it holds to commit."""
    state = sites.server.state
    broadcast = RoundBroadcast(round_index, state.shared, state.centroids)
    sites.train(broadcast, UploadRequest(round_index, Upload.WEIGHTS_AND_KMEANS, centroids=state.centroids))


@pytest.mark.parametrize(
    "round_index, commit, refused",
    [
        (0, None, "has committed 1 rounds; refusing to train round 1"),  # round 1 again, without an outcome
        (0, 1, "is sent round 2's outcome with round 1; refusing"),  # round 1 again, after round 2's outcome
        (2, None, "has committed 1 rounds; refusing to train round 3"),  # round 3 before round 2's outcome
        (3, 2, "is asked to commit round 3, but has committed 1 rounds"),  # round 3 skipped
    ],
)
def test_a_replayed_or_skipped_round_is_refused_and_leaves_the_site_unchanged(
    after_round_1, round_index, commit, refused
):
    run, sites = after_round_1
    run_round(sites.server, sites, 1)  # round 2, honestly: each site committed round 1 with it, not yet round 2
    sites.to_commit = None if commit is None else encode_commit(commit, None)
    before = _files(run)
    with pytest.raises(RoundOutOfOrder, match=refused):
        _train_message(sites, round_index)
    assert _files(run) == before


class OneSiteAnotherModel(InProcessGrid):
    """A server that sends site 0 another W^g in its train message than the other sites."""

    def send_and_receive(self, messages, timeout=None):
        for message in messages:
            record = message.content.config_records.get(TRAIN_RECORD)
            if message.metadata.dst_node_id == min(self.contexts) and record is not None and "shared" in record:
                other = ConfigRecord(dict(record))  # the others' messages share the record: a copy for site 0
                other["shared"] = array_bytes(bytes_array(record["shared"]) + 0.01)
                message.content.config_records[TRAIN_RECORD] = other
        return super().send_and_receive(messages, timeout)


def test_a_site_sent_another_model_is_never_in_a_sum_with_the_others(tmp_path, one_thread):
    """Each site binds its keys and its survivor-list signature to the digest of the model
    it received: a site given another model cannot share keys with the others."""
    run = prepare_flower_run(config_from_dict(TINY), tmp_path / "flower")
    sites = opened_sites(run, OneSiteAnotherModel(run.site_dirs, run.roster))
    report = run_round(sites.server, sites, 0)
    assert 0 not in report.included and report.skipped is None
    views = [e for e in read_entries(run.server_dir / LEDGER_FILE) if e["kind"] == LedgerKind.SECAGG_INSTANCE]
    assert views[0]["participants"]["advertise"] == [1, 2]  # the server refused site 0's keys
