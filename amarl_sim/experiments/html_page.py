"""A Markdown page as one self-contained HTML file (``report.html`` beside ``report.md``).

The Markdown is CommonMark with GitHub's tables, rendered by markdown-it-py; raw HTML in the
text is escaped, not passed through. Each image whose file exists is embedded as a base64
``data:`` URI, so the file stands alone (it can be mailed or opened anywhere).
"""

from __future__ import annotations

import base64
import html
import mimetypes
from pathlib import Path
from urllib.parse import unquote

from markdown_it import MarkdownIt
from markdown_it.token import Token

_STYLE = (
    "body{font-family:sans-serif;max-width:1100px;margin:2em auto}"
    "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #bbb;padding:3px 6px}"
    "pre{background:#f4f4f4;padding:.6em 1em;overflow-x:auto}img{max-width:100%}"
)


def markdown_parser() -> MarkdownIt:
    """CommonMark (fenced blocks, emphasis, links, images) plus GFM tables; no raw HTML."""
    return MarkdownIt("commonmark", {"html": False}).enable("table")


def to_html(markdown: str, base: Path, title: str = "amarl_sim results") -> str:
    """The page as a standalone HTML document.

    Args:
        markdown: the page's Markdown text.
        base: the folder the page's image paths are relative to.
        title: the document's ``<title>``.
    """
    md = markdown_parser()
    tokens = md.parse(markdown)
    _embed_images(tokens, Path(base))
    body = md.renderer.render(tokens, md.options, {})
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>\n"
        f"<style>{_STYLE}</style></head><body>\n{body}</body></html>\n"
    )


def _embed_images(tokens: list[Token], base: Path) -> None:
    """Replace each image's ``src`` by the file's bytes as a ``data:`` URI where the file is
    there (a missing one keeps its path, so the page says which figure it lacks)."""
    for token in tokens:
        for child in token.children or []:
            if child.type != "image":
                continue
            path = base / unquote(str(child.attrGet("src")))  # the parser percent-encodes it
            if path.is_file():
                mime = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
                data = base64.b64encode(path.read_bytes()).decode()
                child.attrSet("src", f"data:{mime};base64,{data}")
