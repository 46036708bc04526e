"""The report's privacy statement, worded from its facts.

It follows the reporting checklist of Ponomareva et al., "How to DP-fy ML: A Practical
Guide to Machine Learning with Differential Privacy" (JAIR 2023, section 5.3): the DP
setting, the data accesses and outputs covered, the unit and adjacency, the accounting
(type, assumptions such as the sampling), the formal statement, and what it does not cover.
"""

from __future__ import annotations

from privacy.dp.record import adjacency_statement, public_statement

from ..schema import PROJECTION_FILE, PrivacyUnit, client_file
from .model import PrivacyReport, StatementItem


def statement(report: PrivacyReport) -> tuple[StatementItem, ...]:
    """The statement section, in the order of the "How to DP-fy ML" reporting checklist."""
    unit = report.privacy_unit
    secagg = report.secagg.enabled
    projected = StatementItem(
        "What is not protected",
        "The locally projected models. After the last round each client replaces its prototypes by "
        "representations of real training segments (projection, Algorithm 2 of the paper). They are not "
        f"differentially private: they stay on the client ({client_file('<id>', PROJECTION_FILE)}), and audit check 3 "
        "verifies that none of them, nor the chosen segments, reached the server.",
    )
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
                "each instance. Secure aggregation alone does not hide a single prototype: secure clustering "
                "releases one sum per K-means iteration over the same prototypes, so when an iteration's summed "
                "change count is 1 the difference of two sums is one prototype, and when a client drops out "
                "between iterations the difference is that client's own statistics. Only differential privacy "
                "bounds this; see docs/secure_clustering.md.",
            )
            if secagg
            else StatementItem(
                "What the server learns",
                "Everything uploaded: secure aggregation was off, so the server received every client's weights "
                "and clustering statistics in the clear (audit check 4 fails for this reason).",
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
            "Every released aggregate of every round (summed model weights and summed clustering statistics), "
            "and hence, as post-processing, the global model after each round and the prototype centroids.",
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


def _sentence(clause: str) -> str:
    """A clause as a sentence: first letter up (only it: ``capitalize`` would lower FedAvg)."""
    return clause[0].upper() + clause[1:] + "."
