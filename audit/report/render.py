"""Printing a report's blocks as Markdown or as self-contained HTML."""

from __future__ import annotations

import base64
import html

from .document import Block, Heading, Paragraph, Table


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
        elif image is not None:
            out.append(f"![{block.caption}]({image})")
        else:
            out.append(f"({block.caption}: written with --out, or embedded in --format html.)")
        out.append("")
    return "\n".join(out)


_STYLE = """
body { font-family: sans-serif; max-width: 72em; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 0.3em 0.6em; text-align: left; vertical-align: top; }
th { background: #eee; }
img { max-width: 100%; }
"""


def render_html(blocks: list[Block], png: bytes | None) -> str:
    esc = html.escape
    title = next((block.text for block in blocks if isinstance(block, Heading)), "Privacy-budget report")
    body = []
    for block in blocks:
        if isinstance(block, Heading):
            body.append(f"<h{block.level}>{esc(block.text)}</h{block.level}>")
        elif isinstance(block, Paragraph):
            body.append(f"<p>{esc(block.text)}</p>")
        elif isinstance(block, Table):
            head = "".join(f"<th>{esc(text)}</th>" for text in block.header)
            rows = "".join("<tr>" + "".join(f"<td>{esc(text)}</td>" for text in row) + "</tr>" for row in block.rows)
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif png is not None:
            data = base64.b64encode(png).decode("ascii")
            body.append(
                f'<figure><img alt="{esc(block.caption)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{esc(block.caption)}</figcaption></figure>"
            )
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head><meta charset="utf-8">'
        f"<title>{esc(title)}</title><style>{_STYLE}</style></head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
