"""Tables and images as one self-contained HTML page (experiments/reproduce.py's report.html,
experiments/evaluate.py --html).

The page needs nothing beside itself: every image (PNG, JPEG, GIF; an animated GIF plays) is
inlined as a base64 data URI, the style sits in the page, and there is no script. Its content
security policy lets it load images from data URIs and nothing else, so a browser opens it
offline exactly as online. Every text (title, headings, cells, captions) is HTML-escaped.
"""
from __future__ import annotations

import base64
import dataclasses
import html
import pathlib
from typing import Sequence

MEDIA_TYPES = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
POLICY = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
STYLE = """
body { font-family: sans-serif; margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
caption { text-align: left; font-weight: bold; padding: 0.3em 0; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f0f0f0; }
tbody tr:nth-child(even) { background: #fafafa; }
figure { margin: 0.5em 0 1.5em; }
figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #555; }
"""


@dataclasses.dataclass(frozen=True)
class Table:
    """A table of text cells under a caption: every row has one cell per header column."""

    caption: str
    header: Sequence[str]
    rows: Sequence[Sequence[str]]

    def __post_init__(self):
        bad = [i for i, row in enumerate(self.rows) if len(row) != len(self.header)]
        if bad:
            raise ValueError(f"table {self.caption!r}: rows {bad} do not have {len(self.header)} cells")

    def markdown(self) -> str:
        """The table (without its caption) as a GitHub markdown table."""
        lines = ["| " + " | ".join(self.header) + " |", "| " + " | ".join("---" for _ in self.header) + " |"]
        return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in self.rows])


@dataclasses.dataclass(frozen=True)
class Image:
    """An image file shown inline under a caption (a PNG figure, an animated GIF video)."""

    caption: str
    path: pathlib.Path


def data_uri(path) -> str:
    """`data:<media type>;base64,...` of an image file; ValueError for a suffix not in MEDIA_TYPES."""
    path = pathlib.Path(path)
    media = MEDIA_TYPES.get(path.suffix.lower())
    if media is None:
        raise ValueError(f"{path}: cannot inline a {path.suffix or 'suffixless'} file, only {sorted(MEDIA_TYPES)}")
    return f"data:{media};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _table(t: Table) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in t.header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>\n" for row in t.rows)
    return (f"<table>\n<caption>{html.escape(t.caption)}</caption>\n"
            f"<thead><tr>{head}</tr></thead>\n<tbody>\n{body}</tbody>\n</table>\n")


def _image(image: Image) -> str:
    caption = html.escape(image.caption)
    return (f'<figure><img src="{data_uri(image.path)}" alt="{caption}">'
            f"<figcaption>{caption}</figcaption></figure>\n")


def write_html(path, title: str, sections: Sequence[tuple[str, Sequence[Table | Image]]]) -> pathlib.Path:
    """Write the page to `path`: `title`, then per (heading, items) of `sections` an <h2> and its
    tables and images in order. Returns the path."""
    parts = ["<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n",
             f'<meta http-equiv="Content-Security-Policy" content="{POLICY}">\n',
             '<meta name="viewport" content="width=device-width, initial-scale=1">\n',
             f"<title>{html.escape(title)}</title>\n<style>{STYLE}</style>\n</head>\n<body>\n",
             f"<h1>{html.escape(title)}</h1>\n"]
    for heading, items in sections:
        parts.append(f"<section>\n<h2>{html.escape(heading)}</h2>\n")
        for item in items:
            if isinstance(item, Table):
                parts.append(_table(item))
            elif isinstance(item, Image):
                parts.append(_image(item))
            else:
                raise TypeError(f"section {heading!r}: items are Table or Image, got {type(item).__name__}")
        parts.append("</section>\n")
    parts.append("</body>\n</html>\n")
    path = pathlib.Path(path)
    path.write_text("".join(parts), encoding="utf-8")
    return path
