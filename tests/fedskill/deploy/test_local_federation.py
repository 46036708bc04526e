"""The secure aggregation instance on Flower's deployment runtime: a SuperLink and three
SuperNodes as separate processes (fedskill/deploy/). A SuperNode killed during MaskedInput
is a dropout the protocol recovers from without revealing its input, and the survivors'
sum is exact; no process is left behind. (With every site present, the training app's
instances over the same stages are exact too: tests/fedskill/deploy/test_flower_train.py
ends equal to the simulation.)"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fedskill.deploy.inputs import create_sites
from fedskill.deploy.local import LocalFederation, _alive, processes_in_groups
from privacy.secagg import ServerView
from privacy.secagg.messages import MaskedInput, UnmaskResponse

pytestmark = pytest.mark.slow

SITES = 3
LENGTH = 1000
KILLED = 1


@pytest.fixture(scope="module")
def sites(tmp_path_factory):
    """Three site directories with identities and inputs exactly representable in the encoding."""
    root = tmp_path_factory.mktemp("federation")
    rng = np.random.default_rng(16)
    inputs = [rng.integers(-(2**20), 2**20, LENGTH) / 2**10 for _ in range(SITES)]  # multiples of 2^-10: no rounding
    dirs, roster = create_sites(root, inputs)
    return root, dirs, roster, inputs


@pytest.fixture(scope="module")
def federation(sites):
    root, dirs, roster, _ = sites
    with LocalFederation(dirs, roster, root / "work") as running:
        yield running


def _run(federation, root: Path, name: str, stage_timeout: float) -> tuple[dict, Path]:
    out = root / name
    federation.run(
        {"out-dir": str(out), "roster": str(federation.roster), "length": LENGTH, "stage-timeout": stage_timeout},
        timeout=300,
    )
    return json.loads((out / "result.json").read_text()), out


def _kill_when_masked_input_opens(federation, out: Path, done: threading.Event) -> None:
    progress = out / "progress.jsonl"
    while not done.is_set():
        if progress.exists() and '"masked_input"' in progress.read_text():
            federation.kill_site(KILLED)
            return
        time.sleep(0.05)


def test_a_site_killed_during_masked_input_is_recovered_without_revealing_its_input(federation, sites):
    root, _, _, inputs = sites
    out = root / "killed"
    done = threading.Event()
    killer = threading.Thread(target=_kill_when_masked_input_opens, args=(federation, out, done))
    killer.start()
    try:
        result, out = _run(federation, root, "killed", stage_timeout=30.0)
    finally:
        done.set()
        killer.join()
    assert federation.supernodes[KILLED].popen.poll() is not None, "the SuperNode was never killed"
    assert result["status"] == "completed"
    assert sorted(result["stages"]) == sorted(["advertise", "share", "masked_input", "consistency", "unmask"])
    survivors = [i for i in range(SITES) if i != KILLED]
    assert result["included"] == survivors
    assert result["stages"]["masked_input"]["accepted"] == survivors
    np.testing.assert_array_equal(np.load(out / "sum.npy"), sum(inputs[i] for i in survivors))

    view = list(ServerView.from_bytes((out / "view.bin").read_bytes()).decoded())
    assert not [m for m in view if isinstance(m, MaskedInput) and m.sender == KILLED]
    responses = [m for m in view if isinstance(m, UnmaskResponse)]
    assert len(responses) == len(survivors)
    # Recovery: the survivors revealed shares of the killed site's mask key (its pairwise
    # masks) and never a share of its self-mask seed b_u, so its input stays hidden.
    assert all(KILLED in {s.peer for s in m.mask_key_shares} for m in responses)
    assert all(KILLED not in {s.peer for s in m.self_mask_shares} for m in responses)


def test_no_process_is_left_behind(federation):
    federation.stop()
    assert len(federation.process_groups) > SITES, "the SuperLink, the SuperNodes and their SuperExecs"
    assert _alive(federation.started_pids) == set()
    assert processes_in_groups(federation.process_groups) == set()
