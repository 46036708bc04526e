"""Synthetic run directories for the audit tests, in the formats the trainer writes.

The secure-aggregation transcripts are real: every instance is run with
``privacy.secagg.simulate`` and the server's view is written from its raw messages, as
``fedskill.rounds.records`` does. The reported epsilons are computed with dp_accounting's PLD
accountant, so an untouched private run passes every check; each test then damages a
copy in one way.

Fixtures: ``private_run`` and ``plaintext_run`` (fresh copies of session-wide templates),
``files`` (:class:`RunFiles`, helpers to read and rewrite a run's files) and ``deployed``
(the private run split into a deployed federation's directories by :func:`deploy`).
"""

from __future__ import annotations

import base64
import functools
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable
from unittest import mock

import numpy as np
import pytest

from audit.ledger import GENESIS, PrivacyLedger, canonical, entry_hash, read_entries
from audit.schema import (
    CHECKPOINTS_DIR,
    CLIENTS_DIR,
    CONFIG_FILE,
    DATA_FILE,
    ENVELOPE_FIELDS,
    LEDGER_FILE,
    PROJECTION_FILE,
    SERVER_VIEW_DIR,
    DecomposabilitySelftestRecord,
    DPRoundRecord,
    PlaintextInstanceRecord,
    ProjectionRecord,
    RoundRecord,
    RunEndRecord,
    RunStartRecord,
    SecAggInstanceRecord,
    client_file,
    server_view_name,
)
from privacy.secagg import SecAggParams, simulate
from privacy.secagg.messages import decode

CLIENTS = 3
ROUNDS = 3
STEPS_PER_ROUND = 20
SAMPLE_RATES = (0.05, 0.05, 0.08)  # per client: one differs, so clients' epsilons differ
NOISE_MULTIPLIER = 1.0
DELTA = 1e-5
TARGET_EPSILON = 8.0
WEIGHTS_LENGTH = 300  # a model-weights upload: long enough for the byte chi-square
K, H, M, D = 5, 4, 3, 4  # clusters = prototypes per client, prototype dim, window m x d
KMEANS_LENGTH = K * H + K + 2  # a clustering-statistics upload: short


@functools.lru_cache(maxsize=None)
def cumulative_pld_epsilons(sample_rate: float, rounds: int = ROUNDS) -> tuple[float, ...]:
    """What an exact accountant reports after each round: the fixture's honest trainer."""
    import dp_accounting
    from dp_accounting import pld

    accountant = pld.PLDAccountant(
        dp_accounting.NeighboringRelation.ADD_OR_REMOVE_ONE, value_discretization_interval=1e-3
    )
    epsilons = []
    for _ in range(rounds):
        event = dp_accounting.PoissonSampledDpEvent(sample_rate, dp_accounting.GaussianDpEvent(NOISE_MULTIPLIER))
        accountant.compose(dp_accounting.SelfComposedDpEvent(event, STEPS_PER_ROUND))
        epsilons.append(accountant.get_epsilon(DELTA))
    return tuple(epsilons)


PUBLIC_UNITS = 400  # each site's declared size
STARTED = 1797465600.0  # 2026-12-17 00:00 UTC: the run_start entry's time
SOFTWARE_VERSION, GIT_COMMIT = "0.1.0", "0123456789abcdef0123456789abcdef01234567"


def _privacy(private: bool) -> dict:
    if not private:
        return {
            "unit": None,
            "adjacency": None,
            "target_epsilon": None,
            "delta": None,
            "accountant": None,
            "public_units": None,
        }
    return {
        "unit": "trajectory",
        "adjacency": "add/remove one trajectory",
        "target_epsilon": TARGET_EPSILON,
        "delta": DELTA,
        "accountant": "opacus.prv",
        "public_units": PUBLIC_UNITS,
    }


def _config(private: bool, secagg: bool) -> dict:
    """The privacy-relevant part of a resolved configuration, as run_start holds it."""
    return {
        "federation": {"clients": CLIENTS, "rounds": ROUNDS, "dropout_rate": 0.0},
        "secagg": {"enabled": secagg, "threshold": 2 / 3, "graph": "complete"},
        "dp": {
            "epsilon": TARGET_EPSILON if private else None,
            "delta": DELTA if private else None,
            "max_grad_norm": 1.0,
            "privacy_unit": "trajectory",
            "public_units": PUBLIC_UNITS if private else None,
            "accountant": "prv",
        },
    }


class _Writer:
    """Writes one synthetic run: the ledger, the server view, the clients' projections."""

    def __init__(self, path: Path, private: bool, secagg: bool) -> None:
        self.path = path
        self.private, self.secagg = private, secagg
        path.mkdir(parents=True)
        (path / CONFIG_FILE).write_text(f"seed: 0\nfederation:\n  clients: {CLIENTS}\n  rounds: {ROUNDS}\n")
        (path / SERVER_VIEW_DIR).mkdir()
        self.ledger = PrivacyLedger(path / LEDGER_FILE)
        self.instances = 0
        self.rng = np.random.default_rng(7)

    def write(self) -> Path:
        start = RunStartRecord(
            config=_config(self.private, self.secagg),
            secagg=self.secagg,
            privacy=_privacy(self.private),
            software_version=SOFTWARE_VERSION,
            git_commit=GIT_COMMIT,
        )
        with mock.patch("audit.ledger.time.time", return_value=STARTED):
            self.ledger.append_record(start)
        if self.private:
            self.ledger.append_record(
                DecomposabilitySelftestRecord(
                    passed=True,
                    relative_change=1e-8,
                    tolerance=1e-5,
                    companion_sizes=[1, 4],
                    units_compared=4,
                    controls_detected={"batch-minimum L_e": True, "realised batch mean": True},
                )
            )
        for number in range(1, ROUNDS + 1):  # rounds as the ledger numbers them, from 1
            if self.private:
                for client in range(CLIENTS):
                    self._dp_round(client, number)
            self._aggregate(number, f"round{number}/weights", WEIGHTS_LENGTH, drop=None)
            # Round 2's clustering loses client 2 after it shared its keys: a survived dropout.
            drop = {"masked_input": [2]} if number == 2 else None
            self._aggregate(number, f"round{number}/kmeans/iter1", KMEANS_LENGTH, drop=drop)
            self.ledger.append_record(
                RoundRecord(round=number, included=list(range(CLIENTS)), skipped=False, reason=None)
            )
        for client in range(CLIENTS):
            self._projection(client)
        self.ledger.append_record(RunEndRecord(rounds_done=ROUNDS))
        return self.path

    def _dp_round(self, client: int, number: int) -> None:
        self.ledger.append_record(
            DPRoundRecord(
                client=client,
                round=number,
                privacy_unit="trajectory",
                adjacency="add/remove one trajectory",
                sample_rate=SAMPLE_RATES[client],
                noise_multiplier=NOISE_MULTIPLIER,
                max_grad_norm=1.0,
                steps=STEPS_PER_ROUND,
                total_steps=STEPS_PER_ROUND * number,
                delta=DELTA,
                epsilon=cumulative_pld_epsilons(SAMPLE_RATES[client])[number - 1],
                target_epsilon=TARGET_EPSILON,
                accountant="opacus.prv",
                skipped=False,
                reason="trained",
            )
        )

    def _aggregate(self, number: int, purpose: str, length: int, drop: dict | None) -> None:
        inputs = [self.rng.normal(scale=0.3, size=length) for _ in range(CLIENTS)]
        name = server_view_name(self.instances)
        if self.secagg:
            self._secure_instance(number, purpose, name, inputs, drop)
        else:
            view = {
                "instance": self.instances,
                "purpose": purpose,
                "plaintext": True,
                "uploads": [{"sender": c, "vector": inputs[c].tolist()} for c in range(CLIENTS)],
                "decoded_sum": np.sum(inputs, axis=0).tolist(),
            }
            (self.path / SERVER_VIEW_DIR / name).write_text(json.dumps(view))
            self.ledger.append_record(
                PlaintextInstanceRecord(round=number, purpose=purpose, included=list(range(CLIENTS)), server_view=name)
            )
        self.instances += 1

    def _secure_instance(self, number: int, purpose: str, name: str, inputs: list, drop: dict | None) -> None:
        result = simulate(inputs, SecAggParams(threshold=2 / 3, clip=1e6), drop=drop, seed=self.instances)
        messages = []
        for raw in result.server_view:
            message = decode(raw)
            messages.append(
                {
                    "stage": message.STAGE.label,
                    "sender": message.sender,
                    "type": type(message).__name__,
                    "bytes": base64.b64encode(raw).decode(),
                }
            )
        view = {
            "instance": self.instances,
            "purpose": purpose,
            "session": result.session_id.hex(),
            "messages": messages,
            "included": list(result.included),
            "decoded_sum": result.sum.tolist(),
        }
        (self.path / SERVER_VIEW_DIR / name).write_text(json.dumps(view))
        responded = {stage: list(members) for stage, members in result.responded.items()}
        self.ledger.append_record(
            SecAggInstanceRecord(
                round=number,
                purpose=purpose,
                session=result.session_id.hex(),
                participants=responded,
                dropouts={stage: sorted(set(range(CLIENTS)) - set(members)) for stage, members in responded.items()},
                threshold=result.threshold,
                graph="complete",
                bits=result.encoding.bits,
                clip=result.encoding.clip,
                frac_bits=result.encoding.frac_bits,
                clip_events=int(sum(result.clip_events)),
                included=list(result.included),
                completed=True,
                error=None,
                server_view=name,
            )
        )

    def _projection(self, client: int) -> None:
        directory = self.path / CLIENTS_DIR / str(client)
        directory.mkdir(parents=True)
        np.savez(
            directory / PROJECTION_FILE,
            prototypes=self.rng.normal(size=(K, H)),
            segment_index=np.arange(K),
            segment_windows=self.rng.normal(size=(K, M, D)).astype(np.float32),
            representations=self.rng.normal(size=(K, H)),
        )
        self.ledger.append_record(
            ProjectionRecord(
                client=client, n_prototypes=K, after_round=ROUNDS, file=client_file(client, PROJECTION_FILE)
            )
        )


@dataclass(frozen=True)
class RunFiles:
    """Read and rewrite a run's files the way each test damages them."""

    @staticmethod
    def ledger_lines(run: Path) -> list[bytes]:
        return (run / LEDGER_FILE).read_bytes().splitlines(keepends=True)

    @staticmethod
    def write_ledger_lines(run: Path, lines: list[bytes]) -> None:
        (run / LEDGER_FILE).write_bytes(b"".join(lines))

    @staticmethod
    def rechain(run: Path, edit: Callable[[list[dict]], list[dict]]) -> None:
        """Rewrite the ledger with ``edit`` applied and a valid chain: a trainer that lies
        consistently, which only the checks after the chain can catch. Written here rather
        than with ``PrivacyLedger``, whose schema check would refuse some of the lies."""
        prev, lines = GENESIS, []
        for seq, entry in enumerate(edit(list(read_entries(run / LEDGER_FILE)))):
            sealed = {**{k: v for k, v in entry.items() if k not in ("seq", "prev", "hash")}, "seq": seq, "prev": prev}
            sealed["hash"] = prev = entry_hash(sealed)
            lines.append(canonical(sealed) + b"\n")
        (run / LEDGER_FILE).write_bytes(b"".join(lines))

    @staticmethod
    def view(run: Path, instance: int) -> dict:
        return json.loads((run / SERVER_VIEW_DIR / server_view_name(instance)).read_text())

    @staticmethod
    def write_view(run: Path, instance: int, view: dict) -> None:
        (run / SERVER_VIEW_DIR / server_view_name(instance)).write_text(json.dumps(view))

    @staticmethod
    def projection(run: Path, client: int) -> dict[str, np.ndarray]:
        with np.load(run / client_file(client, PROJECTION_FILE)) as archive:
            return {name: archive[name] for name in archive.files}


@pytest.fixture(scope="session")
def private_template(tmp_path_factory) -> Path:
    return _Writer(tmp_path_factory.mktemp("template") / "private", private=True, secagg=True).write()


@pytest.fixture(scope="session")
def plaintext_template(tmp_path_factory) -> Path:
    return _Writer(tmp_path_factory.mktemp("template") / "plaintext", private=False, secagg=False).write()


@pytest.fixture
def private_run(private_template, tmp_path) -> Path:
    return Path(shutil.copytree(private_template, tmp_path / "run"))


@pytest.fixture
def plaintext_run(plaintext_template, tmp_path) -> Path:
    return Path(shutil.copytree(plaintext_template, tmp_path / "run"))


@pytest.fixture
def files() -> type[RunFiles]:
    return RunFiles


# -- the deployed layout ------------------------------------------------------------------

# Who writes each kind in a deployed federation, spelled here independently of
# audit.schema.PARTY_KINDS so that the tests check that table instead of repeating it.
SERVER_ENTRY_KINDS = ("run_start", "secagg_instance", "plaintext_instance", "round", "run_end")
SITE_ENTRY_KINDS = ("run_start", "decomposability_selftest", "dp_round", "projection", "explanation", "run_end")
SERVER_COPIED = (CONFIG_FILE, DATA_FILE, CHECKPOINTS_DIR, SERVER_VIEW_DIR)  # what the server's directory holds


@dataclass(frozen=True)
class Deployment:
    """A simulation's run split the way a deployed federation writes it: ``OUT/server/``
    and ``OUT/sites/site-<i>/``, each with its own ledger."""

    out: Path

    @property
    def server(self) -> Path:
        return self.out / "server"

    def site(self, client: int) -> Path:
        return self.out / "sites" / f"site-{client}"


def deploy(run: Path, out: Path) -> Deployment:
    """Split ``run``: the server's files and entries into OUT/server/, each client's
    directory (moved) and entries into OUT/sites/site-<i>/, each ledger re-chained with
    ``PrivacyLedger``, a projection's ``file`` made relative to its site's directory."""
    deployment = Deployment(out)
    deployment.server.mkdir(parents=True)
    for name in SERVER_COPIED:
        source = run / name
        if source.is_dir():
            shutil.copytree(source, deployment.server / name)
        elif source.is_file():
            shutil.copy(source, deployment.server / name)
    entries = list(read_entries(run / LEDGER_FILE))
    _write_ledger(deployment.server / LEDGER_FILE, [e for e in entries if e["kind"] in SERVER_ENTRY_KINDS])
    for directory in sorted((run / CLIENTS_DIR).iterdir()):
        client = int(directory.name)
        site = deployment.site(client)
        site.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(directory, site)
        own = []
        for entry in entries:
            if entry["kind"] not in SITE_ENTRY_KINDS or entry.get("client", client) != client:
                continue
            if "file" in entry:  # relative to the site's directory, no longer to the run's
                entry = {**entry, "file": Path(entry["file"]).relative_to(directory.relative_to(run)).as_posix()}
            own.append(entry)
        _write_ledger(site / LEDGER_FILE, own)
    return deployment


def _write_ledger(path: Path, entries: list[dict]) -> None:
    ledger = PrivacyLedger(path)
    for entry in entries:
        ledger.append(entry["kind"], **{k: v for k, v in entry.items() if k not in ENVELOPE_FIELDS})


@pytest.fixture(scope="session")
def deployed_template(private_template, tmp_path_factory) -> Deployment:
    return deploy(private_template, tmp_path_factory.mktemp("deployed") / "out")


@pytest.fixture
def deployed(deployed_template, tmp_path) -> Deployment:
    """A fresh copy of the private run, deployed."""
    return Deployment(Path(shutil.copytree(deployed_template.out, tmp_path / "out")))
