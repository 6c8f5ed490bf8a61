"""A tiny, dependency-free HTML page writer, and atomic output folders.

:class:`Page` collects blocks (headings, paragraphs, tables, figures, preformatted text, warnings) and renders
one self-contained HTML document (inline CSS; figures are PNG files beside it, referenced relatively).
Every piece of text is escaped here; callers pass plain strings.
"""

from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Page", "save_figure", "fmt", "write_table_csv"]

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;max-width:1150px;margin:1.5em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;border-bottom:2px solid #446;padding-bottom:.2em}
h2{font-size:1.3em;margin-top:1.8em;border-bottom:1px solid #ccd;padding-bottom:.15em}
h3{font-size:1.08em;margin-top:1.3em}
table{border-collapse:collapse;margin:.6em 0 1em 0;font-size:.9em}
th,td{border:1px solid #ccd;padding:.25em .55em;text-align:right}
th{background:#eef}
td:first-child,th:first-child{text-align:left}
pre{background:#f6f6f8;border:1px solid #ddd;padding:.6em;overflow-x:auto;font-size:.82em}
figure{margin:.8em 0}
figure img{max-width:100%;border:1px solid #ddd}
figcaption{font-size:.88em;color:#444}
.warn{background:#fff3cd;border-left:5px solid #e0a800;padding:.4em .8em;margin:.4em 0}
.ok{background:#e8f5e9;border-left:5px solid #43a047;padding:.4em .8em;margin:.4em 0}
.note{background:#eef3fb;border-left:5px solid #5b7db1;padding:.4em .8em;margin:.4em 0}
nav ul{columns:2;font-size:.92em}
table.kv td,table.kv th{text-align:left}
table.kv td:last-child{overflow-wrap:anywhere}
details{margin:.5em 0}
summary{cursor:pointer;color:#335}
"""


#: the source checkout (paths under it are shown relative to it)
REPO_ROOT = Path(__file__).resolve().parents[2]


def shown_path(path) -> str:
    """How a report shows a file path: relative to the repository (or to the working folder) when under it,
    else the file's name alone, so that no report carries the absolute paths of the machine it was made on."""
    if path is None or str(path) == "":
        return ""
    p = Path(str(path))
    if not p.is_absolute():
        return p.as_posix()
    for base in (REPO_ROOT, Path.cwd()):
        try:
            return p.resolve().relative_to(base.resolve()).as_posix()
        except ValueError:
            continue
    return p.name


def scrub_paths(text: str) -> str:
    """``text`` with the repository's and the working folder's absolute prefixes removed."""
    for base in sorted({str(REPO_ROOT.resolve()), str(Path.cwd().resolve())}, key=len, reverse=True):
        if base != "/":
            text = text.replace(base + "/", "")
    return text


def write_table_csv(path, header, rows, number: str = ".9g") -> None:
    """A report's table as CSV (UTF-8: the headers carry units such as MN·s/m): ``header``, then ``rows``, each
    float written with the format ``number``, everything else as it is."""
    import csv

    with open(path, "w", encoding="utf-8", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(header)
        for r in rows:
            wr.writerow([f"{v:{number}}" if isinstance(v, float) else v for v in r])


def fmt(v, digits=4) -> str:
    """A number for a table: ``digits`` significant digits, '-' for None, 'nan'/'inf' spelled out."""
    if v is None:
        return "-"
    if isinstance(v, (bool,)):
        return str(v)
    if isinstance(v, (int,)) and not isinstance(v, bool):
        return f"{v:,}" if abs(v) >= 10_000 else str(v)
    try:
        x = float(v)
    except (TypeError, ValueError):
        return str(v)
    if x != x:
        return "nan"
    if x in (float("inf"), float("-inf")):
        return str(x)
    if x != 0 and (abs(x) >= 1e6 or abs(x) < 1e-4):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}" if abs(x) < 10 ** digits else f"{x:.0f}"


@dataclass
class Page:
    """An HTML document built block by block.

    Parameters
    ----------
    title : str
        The ``<title>`` and the top heading.
    """

    title: str
    blocks: list = field(default_factory=list)
    images: list = field(default_factory=list)  # relative file names of every <img>
    toc: list = field(default_factory=list)
    banners: list = field(default_factory=list)  # shown right under the title, before the table of contents
    anchor_prefix: str = ""  # of the automatic anchors (parts of one page joined by :meth:`extend` stay apart)

    def extend(self, part: "Page"):
        """Append another page's blocks, images, table-of-contents entries and banners (a part of this page
        built on its own, e.g. with another ``anchor_prefix``)."""
        self.blocks.extend(part.blocks)
        self.images.extend(part.images)
        self.toc.extend(part.toc)
        self.banners.extend(part.banners)

    def banner(self, text: str, cls: str = "warn"):
        """A paragraph shown first, under the title and above the table of contents (what a reader must know
        before any number: e.g. the convergence gate's verdict)."""
        self.banners.append(f'<p class="{html.escape(cls)}">{html.escape(text)}</p>')

    def heading(self, text: str, level: int = 2, anchor: str | None = None):
        a = anchor or f"{self.anchor_prefix}s{len(self.blocks)}"
        if level == 2:
            self.toc.append((a, text))
        self.blocks.append(f'<h{level} id="{html.escape(a)}">{html.escape(text)}</h{level}>')

    def para(self, text: str, cls: str | None = None):
        c = f' class="{cls}"' if cls else ""
        self.blocks.append(f"<p{c}>{html.escape(text)}</p>")

    def warning(self, text: str):
        self.para(text, "warn")

    def ok(self, text: str):
        self.para(text, "ok")

    def note(self, text: str):
        self.para(text, "note")

    def bullets(self, items):
        lis = "".join(f"<li>{html.escape(str(i))}</li>" for i in items)
        self.blocks.append(f"<ul>{lis}</ul>")

    def table(self, header, rows, caption: str | None = None, cls: str | None = None):
        """``header``: column names; ``rows``: sequences of cells (numbers go through :func:`fmt`).

        ``cls="kv"`` left-aligns every cell (key/value tables).
        """
        cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
        c = f' class="{html.escape(cls)}"' if cls else ""
        th = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(c if isinstance(c, str) else fmt(c))}</td>"
                                        for c in row) + "</tr>" for row in rows)
        self.blocks.append(f"<table{c}>{cap}<thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>")

    def pre(self, text: str, summary: str | None = None):
        """Preformatted text; with ``summary``, inside a collapsed ``<details>`` block."""
        block = f"<pre>{html.escape(text)}</pre>"
        if summary:
            block = f"<details><summary>{html.escape(summary)}</summary>{block}</details>"
        self.blocks.append(block)

    def open_details(self, summary: str):
        """Start a collapsed block (closed by :meth:`close_details`)."""
        self.blocks.append(f"<details><summary>{html.escape(summary)}</summary>")

    def close_details(self):
        self.blocks.append("</details>")

    def figure(self, filename: str, caption: str, alt: str | None = None):
        """An image file beside the page (``filename`` relative to it)."""
        self.images.append(filename)
        src = html.escape(filename, quote=True)
        self.blocks.append(f'<figure><img src="{src}" alt="{html.escape(alt or caption, quote=True)}">'
                           f"<figcaption>{html.escape(caption)}</figcaption></figure>")

    def render(self) -> str:
        nav = ""
        if len(self.toc) > 2:
            items = "".join(f'<li><a href="#{html.escape(a)}">{html.escape(t)}</a></li>' for a, t in self.toc)
            nav = f"<nav><ul>{items}</ul></nav>"
        body = scrub_paths("\n".join(self.blocks))  # no absolute paths of this machine in a report
        if self.banners:
            nav = scrub_paths("\n".join(self.banners)) + "\n" + nav
        return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
                f'<meta name="generator" content="tmd-bayes">'
                f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head>\n<body>\n"
                f"<h1>{html.escape(self.title)}</h1>\n{nav}\n{body}\n</body></html>\n")


def save_figure(fig, folder: Path, name: str, *, dpi=90, colors: int | None = 256) -> str:
    """Save a Figure as ``folder/name`` (PNG), close it, and return ``name``.

    ``colors``: store the PNG with a palette of at most this many colours (about a third of the bytes of
    a full-colour PNG for these plots; None keeps full colour).
    """
    import io

    import matplotlib.pyplot as plt

    path = Path(folder) / name
    if colors is None:
        fig.savefig(path, dpi=dpi, format="png")
    else:
        from PIL import Image

        buf = io.BytesIO()
        fig.savefig(buf, dpi=dpi, format="png")
        buf.seek(0)
        with Image.open(buf) as im:
            im.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(
                path, format="PNG", optimize=True)
    plt.close(fig)
    return name


