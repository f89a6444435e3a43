"""Look at a ``report.html`` as a reader does: a screenshot from a real headless browser.

The suite checks the HTML's structure (tests/test_paper.py: the fenced block of commands is a
``<pre><code>``, the tables are tables, the figures are embedded); this takes the picture a
person checks by eye, in Chromium without a display:

    apt-get install -y chromium                    # Debian's package
    amarl report runs/paper                        # writes runs/paper/report.md and .html
    python tools/check_report_html.py runs/paper/report.html --out /tmp/report.png

It prints how many code blocks, tables and embedded figures the page holds, writes the PNG
(1200 px wide, ``--height`` px tall: the top of the page, 3000 px by default) and exits 1 where
the page has no code block, no table or an image that is not embedded.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


class _Counts(HTMLParser):
    """Code blocks (``<pre><code>``), tables, and images with and without embedded bytes."""

    def __init__(self) -> None:
        super().__init__()
        self.in_pre = False
        self.code_blocks = self.tables = self.embedded = self.linked = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "pre":
            self.in_pre = True
        elif tag == "code" and self.in_pre:
            self.code_blocks += 1
        elif tag == "table":
            self.tables += 1
        elif tag == "img":
            src = dict(attrs).get("src") or ""
            if src.startswith("data:"):
                self.embedded += 1
            else:
                self.linked += 1

    def handle_endtag(self, tag: str) -> None:
        if tag == "pre":
            self.in_pre = False


def screenshot(page: Path, out: Path, height: int) -> None:
    """The page's top ``height`` px at 1200 px wide, as a PNG, by a headless Chromium."""
    browser = next((b for b in BROWSERS if shutil.which(b)), None)
    if browser is None:
        raise SystemExit(f"check_report_html: none of {', '.join(BROWSERS)} is on PATH; "
                         "install one (apt-get install -y chromium)")
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
           f"--screenshot={out}", f"--window-size=1200,{height}", page.resolve().as_uri()]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    if not out.is_file():
        raise SystemExit(f"check_report_html: {browser} wrote no screenshot to {out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("page", type=Path, help="the report.html to look at")
    parser.add_argument("--out", type=Path, default=Path("report.png"), help="the PNG to write")
    parser.add_argument("--height", type=int, default=3000, help="window height in px")
    args = parser.parse_args(argv)
    if not args.page.is_file():
        raise SystemExit(f"check_report_html: {args.page}: no such file (amarl report <folder> "
                         "writes <folder>/report.html)")
    counts = _Counts()
    counts.feed(args.page.read_text())
    screenshot(args.page, args.out, args.height)
    print(f"{args.page}: {counts.code_blocks} code block(s), {counts.tables} table(s), "
          f"{counts.embedded} embedded figure(s), {counts.linked} linked; screenshot {args.out}")
    return 0 if counts.code_blocks and counts.tables and not counts.linked else 1


if __name__ == "__main__":
    sys.exit(main())
