"""The privacy-budget report of a run, as Markdown, self-contained HTML or JSON.

Three layers, so that every format says the same thing:
1. :func:`build_report` (``facts.py``) gathers the facts into a
   :class:`~audit.report.model.PrivacyReport` (numbers, from the ledger, the recomputation
   and the audit verdicts), including the privacy statement worded from them
   (``statement.py``). JSON is this, serialized.
2. :func:`~audit.report.document.document` (``document.py``) turns a report into a list of
   blocks (headings, paragraphs, tables, the figure).
3. ``render.py`` prints the blocks as Markdown or HTML. The HTML embeds the
   epsilon-per-round plot (``plot.py``) as a base64 PNG, so the file is complete on its own.
"""

from __future__ import annotations

from pathlib import Path

from ..run_dir import Run
from .document import Figure, document
from .facts import build_report
from .plot import plot_epsilon
from .render import render_html, render_markdown

FORMATS = ("md", "html", "json")


def write_report(run: Run, fmt: str, out: Path | None) -> str:
    """Render ``run``'s report; write it to ``out`` (Markdown also gets ``out`` with .png) or
    return it for printing. Returns the text."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    report = build_report(run)
    if fmt == "json":
        text = report.to_json()
    else:
        blocks = document(report)
        png = plot_epsilon(report) if any(isinstance(block, Figure) for block in blocks) else None
        if fmt == "html":
            text = render_html(blocks, png)
        else:
            image = None
            if out is not None and png is not None:
                image_path = out.with_suffix(".png")
                image_path.write_bytes(png)
                image = image_path.name
            text = render_markdown(blocks, image)
    if out is not None:
        out.write_text(text)
    return text


__all__ = ["FORMATS", "build_report", "write_report"]
