"""The report's claims in words, worded from its facts: the privacy statement and the
secure-aggregation threat model.

The statement follows the reporting checklist of Ponomareva et al., "How to DP-fy ML: A
Practical Guide to Machine Learning with Differential Privacy" (JAIR 2023, section 5.3): the
DP setting, the data accesses and outputs covered, the unit and adjacency, the accounting
(type, assumptions such as the sampling), the formal statement, and what it does not cover.
The threat model states what ``privacy/secagg`` guarantees (``docs/secagg.md``) for the
run's threshold and graph.
"""

from __future__ import annotations

from privacy.dp.record import adjacency_statement, public_statement

from ..schema import (
    EXPLANATIONS_DIR,
    PROJECTION_FILE,
    PROTOTYPES_PLOT_FILE,
    TRAINING_CURVES_FILE,
    PrivacyUnit,
    client_file,
)
from .model import PrivacyReport, SecAggSummary, StatementItem


def statement(report: PrivacyReport) -> tuple[StatementItem, ...]:
    """The statement section, in the order of the "How to DP-fy ML" reporting checklist."""
    unit = report.privacy_unit
    secagg = report.secagg.enabled
    projected = _not_protected(report)
    verifiable = StatementItem(
        "Transparency and verifiability",
        "Every number in this report is recomputed from the run directory by `fedskill-secure audit RUN_DIR` "
        f"and `fedskill-secure report RUN_DIR`. The ledger's head hash is {report.ledger_head}: keep a copy "
        "outside the run directory, since a ledger rewritten from scratch can only be told apart by it.",
    )
    if unit is None:  # exactly when report.private is False
        server = (
            StatementItem(
                "What secure aggregation does not hide",
                "The server received only masked uploads and learned only the sums over the clients included in "
                "each instance. "
                + (
                    "Secure aggregation alone does not hide a single prototype: secure clustering "
                    "releases one sum per K-means iteration over the same prototypes, so when an iteration's summed "
                    "change count is 1 the difference of two sums is one prototype, and when a client drops out "
                    "between iterations the difference is that client's own statistics. Only differential privacy "
                    "bounds this; see docs/secure_clustering.md."
                    if report.has_prototypes
                    else "Secure aggregation alone does not hide what the sums themselves reveal about the clients' "
                    "data (the global model after each round is computed from them); only differential privacy "
                    "bounds that."
                ),
            )
            if secagg
            else StatementItem(
                "What the server learns",
                "Everything uploaded: secure aggregation was off, so the server received every client's weights "
                + ("and clustering statistics " if report.has_prototypes else "")
                + "in the clear (audit check 4 fails for this reason).",
            )
        )
        return (
            StatementItem(
                "DP setting",
                "None: this run was trained without differential privacy. No epsilon applies to any client.",
            ),
            server,
            projected,
            verifiable,
        )
    weaker = (
        " Segment-level protection is weaker than trajectory-level: a patient's stay spans several segments, "
        "so the stay as a whole is protected only as a group of that many units."
        if unit == PrivacyUnit.SEGMENT
        else ""
    )
    per_client = "; ".join(
        f"client {c.client}: ({c.epsilon:.3f}, {c.delta:g})-DP reported, epsilon {c.epsilon_pld:.3f} recomputed"
        for c in report.clients
        if c.epsilon is not None
    )
    return (
        StatementItem(
            "DP setting",
            "Each client (hospital) runs DP-SGD on its own data with one accountant for the whole federation. "
            "Its guarantee covers everything derived from its uploads, against the server and the other clients, "
            "without trusting the aggregation"
            + (" (secure aggregation in addition hides each upload inside the sum)." if secagg else "."),
        ),
        StatementItem(
            "What is protected",
            (
                "Every released aggregate of every round (summed model weights and summed clustering statistics), "
                "and hence, as post-processing, the global model after each round and the prototype centroids."
                if report.has_prototypes
                else "Every released aggregate of every round (summed model weights: the model has no prototypes "
                "and nothing else is aggregated), and hence, as post-processing, the global model after each round."
            ),
        ),
        projected,
        StatementItem(
            "Privacy unit and adjacency", f"Unit: one {unit}. {_sentence(adjacency_statement(unit))}{weaker}"
        ),
        StatementItem("Assumed public", _sentence(public_statement(unit, report.public_units))),
        StatementItem(
            "Accounting",
            "; ".join(report.accountants)
            + ". Composition per client over every DP-SGD step of every round, never reset by a round or a restart.",
        ),
        StatementItem(
            "Sampling",
            f"{report.sampling} sampling of units at each client's recorded sample rate, "
            "which is what both accountants assume.",
        ),
        StatementItem("Formal statement", f"Add/remove-one-{unit} differential privacy per client: {per_client}."),
        StatementItem(
            "Not covered by the accounting",
            "Hyperparameter tuning (noise, clipping, learning rate, rounds, chosen on any data) and repeated runs "
            "on the same data are not accounted for; nor is anything released outside the recorded aggregates.",
        ),
        StatementItem(
            "Noise generation",
            "Gaussian noise is drawn from a CSPRNG in floating point. The accounting assumes exact real-valued "
            "Gaussian noise; floating-point sampling deviates from it (Mironov, CCS 2012), so the guarantee is "
            "that of the idealised mechanism.",
        ),
        verifiable,
    )


def _not_protected(report: PrivacyReport) -> StatementItem:
    """What stays at each client and is not differentially private: the projection's files
    (a model with prototypes), the explanations and the training curves."""
    if not report.has_prototypes:
        return StatementItem(
            "What is not protected",
            f"The site's own training curves: `{client_file('<id>', TRAINING_CURVES_FILE)}` (its losses and "
            f"validation metrics per round) is not differentially private and stays in the client's directory. "
            f"The run's model ({report.model_kind}) has no prototypes, so there is no projection and nothing to "
            "explain: no client file holds projected training segments, and audit check 3 does not apply.",
        )
    return StatementItem(
        "What is not protected",
        "The locally projected models and their picture. After the last round each client replaces its "
        "prototypes by representations of real training segments (projection, Algorithm 2 of the paper). "
        f"Neither file is differentially private: `{client_file('<id>', PROJECTION_FILE)}` holds the "
        f"representations and the chosen segments, and `{client_file('<id>', PROTOTYPES_PLOT_FILE)}` draws "
        "those real training segments (each one's path, start, end and target). Both stay in the client's "
        "directory: share them only as the training data itself. Audit check 3 verifies that none of the "
        "projected vectors, nor the chosen segments the picture draws, reached the server. The same holds for "
        f"what `fedskill-secure explain` writes under `{client_file('<id>', EXPLANATIONS_DIR)}/` (real segments, "
        "trajectories and their representations; check 3 searches the server's view for them too) and for "
        f"`{client_file('<id>', TRAINING_CURVES_FILE)}` (the site's losses and validation metrics per round)."
        + _segments_held(report),
    )


def _segments_held(report: PrivacyReport) -> str:
    counts = [f"client {c.client}: {c.projected_segments}" for c in report.clients if c.projected_segments is not None]
    return f" Distinct training segments each client's files hold: {', '.join(counts)}." if counts else ""


def threat_model(secagg: SecAggSummary) -> tuple[StatementItem, ...]:
    """What secure aggregation guarantees against the server, for the run's threshold and graph."""
    if not secagg.enabled:
        return (
            StatementItem(
                "Secure aggregation off",
                "The server is trusted with every upload: it received each client's weights and clustering "
                "statistics in the clear.",
            ),
        )
    n, floor = secagg.federation_size, secagg.floor
    if len(secagg.thresholds) != 1 or len(secagg.graphs) != 1 or n is None or floor is None:
        recorded = ", ".join(map(str, secagg.thresholds)) or "none"
        return (
            StatementItem(
                "Threshold",
                f"Not stated: the ledger records thresholds {recorded} and graphs "
                f"{', '.join(secagg.graphs) or 'none'}, not one of each for a federation of known size.",
            ),
            *_server_limits(),
        )
    (t,), (graph,) = secagg.thresholds, secagg.graphs
    holders = (
        f"the n = {n} clients" if graph == "complete" else "each client's holders (its graph neighbours and itself)"
    )
    threshold = StatementItem(
        "Threshold",
        f"t = {t} of {holders}. Each client's two mask secrets (its self-mask seed and its mask key) are "
        "Shamir-shared so that any t shares rebuild a secret and fewer reveal nothing about it. The server "
        "removes the masks from a sum only with the shares of t clients and t clients' signatures on one list "
        f"of survivors, and no sum covers fewer than {floor} clients (the roster floor max(2, t of the "
        "federation), counted against the whole federation: neither dropouts nor an instance with fewer "
        "participants lowers it).",
    )
    if graph == "complete":
        lying = max(0, 2 * t - n - 1)
        tolerated = "no client colludes with it" if lying == 0 else f"at most {lying} clients collude with it"
        collusion = (
            f"A server that follows the protocol, together with up to t - 1 = {t - 1} colluding clients, cannot "
            "rebuild any other client's secrets: it learns the sums, less the colluders' own uploads. When a sum "
            "covers the colluders and a single other client, that is this client's upload; here a sum may cover "
            f"as few as {floor} clients. A server that lies about who dropped out cannot obtain both secrets of "
            f"a live client as long as {tolerated} (in general, at most 2t - n - 1 clients): every honest client "
            "signs one survivor list, reveals one share per peer and unmasks only for a list that t clients "
            "signed. With more colluders, who sign two different lists, the server could unmask one client's "
            "upload."
        )
    else:
        collusion = (
            "The bounds hold per neighbourhood: a server colluding with fewer than t of a client's holders "
            "cannot rebuild its secrets, and t is a majority of every neighbourhood, so that client's holders "
            "cannot be split between two survivor lists. This implementation does not claim Bell et al.'s "
            "full malicious-server analysis of the sparse graph (docs/secagg.md)."
        )
    return (threshold, StatementItem("Who may collude", collusion), *_server_limits())


def _server_limits() -> tuple[StatementItem, ...]:
    return (
        StatementItem(
            "What the server learns",
            "Each released sum, which clients took part in each protocol stage and which dropped out, the "
            "vectors' lengths and the encoding. Secure aggregation does not hide what several sums give away "
            "together (differences between sums over different clients or clustering iterations, "
            "docs/secure_clustering.md); only differential privacy bounds that.",
        ),
        StatementItem(
            "What a lying server cannot do",
            "Substitute a client's keys (every advertisement is signed with the client's Ed25519 identity key, "
            "checked against the roster); replay keys or messages from another instance (the session id is in "
            "every header and signed payload); ask a client for both shares of one peer, or ask twice (refused); "
            "unmask a survivor set below the floor or, in the sparse graph, not connected; unmask a re-run round "
            "for a second survivor set (each client's participation log allows one per purpose, across "
            "restarts). Audit check 4 verifies from the server's view that every masked input looks uniform and "
            "that no client's two secrets were both revealed.",
        ),
        StatementItem(
            "What it can do, and what is assumed",
            "It can make an instance fail (claim dropouts, withhold messages): the round is then skipped and "
            "releases nothing. It chooses which advertisements to forward, and so can shrink an instance down to "
            "the floor. Assumed, not checked: clients follow the protocol (a malicious client can spoil the sum, "
            "not learn more), and each client's channel to the server is authenticated (TLS in a deployment; "
            "the simulation's router plays that role).",
        ),
    )


def _sentence(clause: str) -> str:
    """A clause as a sentence: first letter up (only it: ``capitalize`` would lower FedAvg)."""
    return clause[0].upper() + clause[1:] + "."
