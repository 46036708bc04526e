"""Printing a report's blocks as Markdown or as self-contained HTML."""

from __future__ import annotations

import base64
import html
import re

from .document import Block, Facts, Figure, Heading, Paragraph, Table

CODE_SPAN = re.compile(r"`([^`]+)`")  # Markdown's inline code, as the blocks' texts write it


def render_markdown(blocks: list[Block], image: str | None) -> str:
    """``image``: path of the plot to link, or None to say where the plot is instead."""

    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    out = []
    for block in blocks:
        if isinstance(block, Heading):
            out.append(f"{'#' * block.level} {block.text}")
        elif isinstance(block, Paragraph):
            out.append(block.text)
        elif isinstance(block, Table):
            out.append("| " + " | ".join(map(cell, block.header)) + " |")
            out.append("|" + "---|" * len(block.header))
            out += ["| " + " | ".join(map(cell, row)) + " |" for row in block.rows]
        elif isinstance(block, Facts):
            out += [f"- **{label}**: {value}" for label, value in block.rows]
        elif image is not None:
            out.append(f"![{block.caption}]({image})")
        else:
            out.append(f"({block.caption}: written with --out, or embedded in --format html.)")
        out.append("")
    return "\n".join(out)


_STYLE = """
body { font-family: sans-serif; max-width: 72em; margin: 2em auto; color: #222; line-height: 1.4; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: left; vertical-align: top; }
thead th { background: #eee; }
tbody th { background: #f6f6f6; font-weight: 600; white-space: nowrap; }
code { font-family: monospace; background: #f3f3f3; padding: 0 0.2em; }
img { max-width: 100%; }
figcaption { font-size: 0.9em; color: #444; }
"""


def _inline(text: str) -> str:
    """``text`` escaped, with its `code` spans as <code> elements."""
    return CODE_SPAN.sub(lambda match: f"<code>{match.group(1)}</code>", html.escape(text))


def _html_block(block: Block, png: bytes | None) -> str | None:
    esc = html.escape
    if isinstance(block, Heading):
        return f"<h{block.level}>{esc(block.text)}</h{block.level}>"
    if isinstance(block, Paragraph):
        return f"<p>{_inline(block.text)}</p>"
    if isinstance(block, Table):
        head = "".join(f'<th scope="col">{esc(text)}</th>' for text in block.header)
        rows = "".join("<tr>" + "".join(f"<td>{_inline(text)}</td>" for text in row) + "</tr>" for row in block.rows)
        return f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"
    if isinstance(block, Facts):
        rows = "".join(
            f'<tr><th scope="row">{esc(label)}</th><td>{_inline(value)}</td></tr>' for label, value in block.rows
        )
        return f"<table><tbody>{rows}</tbody></table>"
    assert isinstance(block, Figure)
    image = block.png if block.png is not None else png
    if image is None:
        return None
    data = base64.b64encode(image).decode("ascii")
    return (
        f'<figure><img alt="{esc(block.caption)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{esc(block.caption)}</figcaption></figure>"
    )


def render_html(blocks: list[Block], png: bytes | None) -> str:
    title = next((block.text for block in blocks if isinstance(block, Heading)), "Privacy-budget report")
    body = [text for block in blocks if (text := _html_block(block, png)) is not None]
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
