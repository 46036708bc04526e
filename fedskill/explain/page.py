"""The front door of ``fedskill-secure explain``: the five parts, as one page or a folder of PNGs.

Each part (``PARTS``, in page order) turns a :class:`~fedskill.explain.site.Site` into
blocks of the audit report's document model (headings, paragraphs, tables, figures;
``audit.report.document``), printed by the same renderer into one self-contained HTML
page with the figures embedded, and into the figures and nothing else for ``--format png``.

What is written, all of it client-private, and in this order (nothing at all on an error):

1. ``clients/<id>/explanations/NNNN.npz``: every segment window and representation the
   output shows (``audit.schema.EXPLANATION_ARRAYS``), so that the audit can check that none
   of them ever appears in the server's view (check 3);
2. the page (default ``clients/<id>/explanations/NNNN.html``) or the PNGs (default the
   folder ``clients/<id>/explanations/NNNN/``), or ``--out``, which must lie in that same
   folder (:func:`explanations_folder`) once links and ".." are resolved: anywhere else it
   could overwrite the run's records (the ledger, a checkpoint) or put the site's data
   where the server's files are;
3. an ``explanation`` entry in the ledger saying what was produced, never what it shows:
   not even which trajectory the default rule picked from the site's data (only an id the
   user gave with ``--trajectory`` is recorded).
"""

from __future__ import annotations

import io
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure as MatplotlibFigure

from audit.ledger import PrivacyLedger
from audit.report.document import Block, Facts, Figure, Heading, Paragraph, Table
from audit.report.render import render_html
from audit.schema import EXPLANATIONS_DIR, LEDGER_FILE, client_file, explanation_file
from fedskill.explain import FORMATS
from fedskill.explain.curves import curves_figure, training_curves
from fedskill.explain.heatmaps import N_NEIGHBOURS, nearest_segments, prototype_heatmap_figure
from fedskill.explain.prototypes import _first_with_same_segment, prototype_figure
from fedskill.explain.representation import representation_figure, representation_space, sampling_note
from fedskill.explain.site import ExplainError, Site, load_site
from fedskill.explain.trajectory import explain_trajectory, prototype_labels, segment_lines, trajectory_figure
from fedskill.explain.usage import prototype_usage, usage_figure
from fedskill.projection import Projection
from fedskill.rounds.records import record_explanation

DPI = 90


@dataclass
class Part:
    """One part of an explanation: what it prints, and the data it shows, for the audit."""

    name: str  # as the ledger entry lists it
    blocks: list[Block]
    windows: list[np.ndarray] = field(default_factory=list)  # (n, m, d) arrays of segment windows shown
    representations: list[np.ndarray] = field(default_factory=list)  # (n, h) arrays of representations shown


def png(figure: MatplotlibFigure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI)
    return buffer.getvalue()


def _segment_origin(site: Site, segment: int) -> str:
    """Where a training segment comes from, e.g. "trajectory 12, steps 9-16" (steps from 1)."""
    segments = site.client.train_segments
    j = int(np.searchsorted(segments.unit_offsets, segment, side="right") - 1)
    trajectory = site.client.train_trajectories[j]
    stop = min((segment - segments.unit_offsets[j] + 1) * site.m, len(trajectory))
    start = max(stop - site.m, 0) + 1
    return f"trajectory {trajectory.id}, " + (f"steps {start}-{stop}" if start < stop else f"step {stop}")


# -- the parts ----------------------------------------------------------------------------


def representation_part(site: Site, trajectory_id: int | None) -> Part:
    space = representation_space(site)
    statistic = "mean action level" if site.metadata.ordinal_actions else "most frequent action"
    return Part(
        "representation space",
        [
            Heading("1. Representation space"),
            Paragraph(
                "Each dot is one of the site's training segments, placed by its representation (the encoder's "
                f"output) and coloured by its {statistic}; each star is a projected prototype, coloured by its own "
                "segment. Segments of one skill should form a cluster of one colour with a prototype among them "
                "(the paper's Figure 4). t-SNE keeps neighbourhoods but not distances; PCA keeps the two "
                "directions of largest variance."
            ),
            Paragraph(sampling_note(space)),
            Figure(
                f"t-SNE and PCA of client {site.client.id}'s training segment representations",
                png(representation_figure(space, site.metadata)),
            ),
        ],
        representations=[space.representations],
    )


def prototypes_part(site: Site, trajectory_id: int | None) -> Part:
    blocks = nearest_segments(site)
    labels = prototype_labels(site)
    share = site.training_share
    same = _first_with_same_segment(site.prototype_segments)
    printed: list[Block] = [
        Heading("2. Prototypes"),
        Paragraph(
            "Each projected prototype is a real training segment of this site; its heat map (bold frame) shows the "
            "features (rows) over the segment's steps (columns), min-max scaled over the site's training states, "
            f"with the action at each step in the strip beneath. Beside it, its {N_NEIGHBOURS} nearest other "
            "training segments in representation space (the paper's Figure 5 a-b). A prototype whose neighbours "
            "look like it and took the same actions stands for a skill the site's data really has."
        ),
        Figure("Prototypes and their nearest training segments", png(prototype_heatmap_figure(site, blocks))),
    ]
    if site.metadata.segment_drawing == "four_rooms":  # grid-world states are positions: also drawn on the map
        projection = Projection(site.prototypes, site.prototype_segments, np.zeros(site.k), share)
        map_figure = prototype_figure(
            site.train_windows[site.prototype_segments],
            projection,
            site.metadata,
            f"client {site.client.id}: projected prototypes (share of its training segments)",
        )
        printed.append(Figure("The prototypes' segments on the four-rooms map", png(map_figure)))
    printed.append(
        Table(
            ("prototype", "its segment", "share of training segments", "action summary", "note"),
            tuple(
                (
                    f"p{i}",
                    _segment_origin(site, segment),
                    f"{share[i]:.1%}",
                    labels[i],
                    f"same segment as p{same[i]}" if i in same else ("unused" if share[i] == 0 else ""),
                )
                for i, segment in enumerate(site.prototype_segments.tolist())
            ),
        )
    )
    shown = np.array([[b.segment, *b.neighbours.tolist()] for b in blocks]).reshape(-1)
    return Part(
        "prototypes",
        printed,
        windows=[site.train_windows[shown]],
        representations=[site.train_representations[shown]],
    )


def trajectory_part(site: Site, trajectory_id: int | None) -> Part:
    explanation = explain_trajectory(site, trajectory_id)
    labels = prototype_labels(site)
    trajectory = explanation.trajectory
    how = (
        "given with --trajectory"
        if trajectory_id is not None
        else f"chosen by the default rule: {explanation.chosen_by}"
    )
    lines = segment_lines(explanation, labels)
    return Part(
        "trajectory",
        [
            Heading(f"3. Trajectory {trajectory.id}"),
            Paragraph(
                f"Trajectory {trajectory.id} of the site's {explanation.part} data ({how}): the features that change "
                "most over it, the expert's and the model's action at each step, its segments (dashed lines), and "
                "each segment's skill weights, the similarity shares over the prototypes that make its skill "
                "embedding (the paper's Figure 5 c-d). Each segment's background has the colour of its top "
                "prototype's action summary."
            ),
            Figure(f"Trajectory {trajectory.id} step by step", png(trajectory_figure(site, explanation, labels))),
            Table(("segment", "skill weights (top prototypes)"), tuple(tuple(line.split(": ", 1)) for line in lines)),
        ],
        windows=[explanation.segment_windows],
        representations=[explanation.representations],
    )


def usage_part(site: Site, trajectory_id: int | None) -> Part:
    usage = prototype_usage(site)
    labels = prototype_labels(site)
    same = _first_with_same_segment(site.prototype_segments)
    share = usage.test_counts / max(usage.test_steps, 1)

    def note(i: int) -> str:
        notes = (["unused: no training segment is nearest to it"] if i in usage.unused else []) + (
            [f"same segment as p{same[i]}"] if i in same else []
        )
        return "; ".join(notes)

    never = ", ".join(f"p{i}" for i in usage.never_top) or "none"
    return Part(
        "usage",
        [
            Heading("4. Prototype usage"),
            Paragraph(
                f"At each of the {usage.test_steps} steps of the site's test trajectories, the top prototype is the "
                "one with the largest skill weight. A prototype that is never the top one takes little part in the "
                "site's decisions; one that no training segment is nearest to explains none of its data (a dead "
                f"prototype). Never the top one: {never}."
            ),
            Figure("How often each prototype is the top one", png(usage_figure(usage, labels))),
            Table(
                (
                    "prototype",
                    "action summary",
                    "top at test steps",
                    "share of test steps",
                    "share of training segments",
                    "note",
                ),
                tuple(
                    (
                        f"p{i}",
                        labels[i],
                        str(int(usage.test_counts[i])),
                        f"{share[i]:.1%}",
                        f"{usage.training_share[i]:.1%}",
                        note(i),
                    )
                    for i in range(site.k)
                ),
            ),
        ],
    )


def curves_part(site: Site, trajectory_id: int | None) -> Part:
    curves = training_curves(site)
    printed: list[Block] = [
        Heading("5. Training curves"),
        Paragraph(
            "After every round the site scored the model it started the next round from (the global weights with "
            "its own prototypes) on its own data: the mean of each loss term over its training segments and the "
            "action metrics on its validation trajectories. In a DP run, the epsilon the site had spent after each "
            "round, from its ledger entries."
        ),
    ]
    if curves.empty:
        printed.append(Paragraph("This run recorded no training curves, and it is not a DP run: nothing to draw."))
    else:
        printed.append(Figure("Training curves", png(curves_figure(curves))))
        if not curves.points:
            printed.append(Paragraph("This run recorded no loss or validation curves; only its epsilon is drawn."))
    return Part("training curves", printed)


PARTS: tuple[Callable[[Site, int | None], Part], ...] = (
    representation_part,
    prototypes_part,
    trajectory_part,
    usage_part,
    curves_part,
)


# -- the page -----------------------------------------------------------------------------


def _introduction(site: Site) -> list[Block]:
    client = site.client
    meta = site.metadata
    kind = "ordered levels" if meta.ordinal_actions else "unordered choices"
    return [
        Heading(f"Explanation of client {client.id}'s model: {site.run_dir}", 1),
        Paragraph(
            f"This page shows real training and test data of client {client.id}. It is not differentially private "
            "and was never sent to the server: keep it at the site."
        ),
        Facts(
            (
                ("run directory", str(site.run_dir)),
                ("client", str(client.id)),
                ("rounds trained", str(site.rounds)),
                (
                    "training data",
                    f"{len(client.train_trajectories)} trajectories, "
                    f"{client.train_segments.n_segments} segments of {site.m} steps",
                ),
                ("test data", f"{len(client.test_trajectories)} trajectories"),
                ("model explained", f"the global weights with the client's {site.k} projected prototypes"),
                ("features", f"{meta.n_features}: {', '.join(meta.feature_names)}"),
                ("actions", f"{meta.n_actions} {kind}: {', '.join(meta.action_names)}"),
            )
        ),
    ]


@dataclass(frozen=True)
class Explanation:
    number: int  # the client's explanation number, from 1
    data: Path  # the .npz of what it shows
    output: Path  # the page, or the folder of PNGs


_NUMBERED = re.compile(r"^(\d{4})\.npz$")


def explanations_folder(run_dir: Path, client: int) -> Path:
    """``clients/<id>/explanations/`` of the run in ``run_dir``: the one folder ``explain``
    writes in. (A deployed site's directory, whose files are not under ``clients/<id>/``,
    is not a run directory ``load_site`` reads: it is refused before anything is written.)"""
    return run_dir / client_file(client, EXPLANATIONS_DIR)


def _next_number(run_dir: Path, client: int) -> int:
    directory = explanations_folder(run_dir, client)
    taken = [int(match.group(1)) for path in directory.glob("*.npz") if (match := _NUMBERED.match(path.name))]
    return max(taken, default=0) + 1


def _check_output(run_dir: Path, client: int, fmt: str, out: Path) -> None:
    """Refuse an output outside the client's explanations folder (after resolving links and
    ".."), the folder itself, a data file's name, or a path not of the format's kind."""
    folder = explanations_folder(run_dir, client)
    own = run_dir.resolve() / client_file(client, EXPLANATIONS_DIR)  # the folder, no link followed
    if folder.resolve() != own:
        raise ExplainError(
            f"client {client}'s explanations folder {folder} is a link to {folder.resolve()}; "
            "an explanation is written only in the client's own folder"
        )
    resolved = out.resolve()
    if not resolved.is_relative_to(own):
        raise ExplainError(
            f"--out {out} lies in {resolved.parent}, outside client {client}'s explanations folder {folder}; "
            "an explanation is written only there"
        )
    if resolved == own:
        raise ExplainError(f"--out {out} is client {client}'s explanations folder itself; name a page or folder in it")
    if resolved.suffix.lower() == ".npz":
        raise ExplainError(f"--out {out}: an .npz there is an explanation's data, which the audit reads")
    blocking = next((p for p in resolved.parents if p.is_relative_to(own) and p.exists() and not p.is_dir()), None)
    if blocking is not None:
        raise ExplainError(f"--out {out} lies under {blocking}, which is a file")
    if fmt == "html" and out.is_dir():
        raise ExplainError(f"--out {out} is a directory; --format html writes one file")
    if fmt == "png" and out.exists() and not out.is_dir():
        raise ExplainError(f"--out {out} is a file; --format png writes a folder of figures")


def write_explanation(
    run_dir: Path, client: int, trajectory: int | None = None, fmt: str = "html", out: Path | None = None
) -> Explanation:
    """Explain ``client`` of the finished run in ``run_dir``; see the module docstring."""
    if fmt not in FORMATS:
        raise ExplainError(f"--format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    site = load_site(run_dir, client)
    if trajectory is not None:
        site.trajectory(trajectory)  # an unknown id is refused before anything is drawn
    number = _next_number(run_dir, client)
    output = out if out is not None else run_dir / explanation_file(client, number, ".html" if fmt == "html" else "")
    _check_output(run_dir, client, fmt, output)
    parts = [build(site, trajectory) for build in PARTS]
    blocks = _introduction(site) + [block for part in parts for block in part.blocks]

    data = run_dir / explanation_file(client, number, ".npz")
    data.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        data,
        segment_windows=np.concatenate([w for part in parts for w in part.windows]),
        representations=np.concatenate([r for part in parts for r in part.representations]),
    )
    if fmt == "html":
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(render_html(blocks, None), encoding="utf-8")  # the page declares utf-8
    else:
        output.mkdir(parents=True, exist_ok=True)
        figures = [block for block in blocks if isinstance(block, Figure) and block.png is not None]
        for i, figure in enumerate(figures, start=1):
            slug = re.sub(r"[^a-z0-9]+", "-", figure.caption.lower()).strip("-")[:60]
            (output / f"{i}-{slug}.png").write_bytes(figure.png or b"")
    record_explanation(
        PrivacyLedger(run_dir / LEDGER_FILE),
        client=client,
        trajectory=trajectory,  # the user's choice, or None: the default rule's pick is the data's
        parts=[part.name for part in parts],
        fmt=fmt,
        file=explanation_file(client, number, ".npz"),
        output=str(output.resolve().relative_to(run_dir.resolve())),  # in the explanations folder
    )
    return Explanation(number, data, output)
