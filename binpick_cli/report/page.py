"""The report page: sections of paragraphs, tables and figures, rendered as one self-contained HTML
file (images inline as data: URIs, CSS inline, no script, nothing fetched) and as Markdown whose
figures are PNG files in a folder beside it.
"""

from __future__ import annotations

import base64
import dataclasses
import html

SCHEMA = "binpick.report"
SCHEMA_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Paragraph:
    text: str
    kind: str = "text"  # text | note (a caveat, drawn muted) | missing (an input the run lacks)


@dataclasses.dataclass(frozen=True)
class Table:
    caption: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    note: str = ""


@dataclasses.dataclass(frozen=True)
class Figure:
    name: str  # file name in the Markdown's folder, e.g. "dataset_preview_000000.png"
    png: bytes
    caption: str


Block = Paragraph | Table | Figure


@dataclasses.dataclass(frozen=True)
class Section:
    id: str
    title: str
    blocks: tuple[Block, ...]


@dataclasses.dataclass(frozen=True)
class Page:
    title: str
    subtitle: str
    sections: tuple[Section, ...]
    generator: str  # "binpick <version>"

    def figures(self) -> list[Figure]:
        return [b for s in self.sections for b in s.blocks if isinstance(b, Figure)]


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0;color:#1b1f24;background:#fafbfc}
header{background:#1f3a5f;color:#fff;padding:1.2em 2em}header h1{margin:0 0 .2em}header p{margin:0;opacity:.85}
nav{position:sticky;top:0;background:#fff;border-bottom:1px solid #d0d7de;padding:.5em 2em;z-index:1}
nav a{margin-right:1.2em;color:#1f3a5f;text-decoration:none;font-weight:600}
main{padding:0 2em 3em;max-width:1200px}
section{background:#fff;border:1px solid #d0d7de;border-radius:6px;margin:1.5em 0;padding:.5em 1.5em 1.2em}
table{border-collapse:collapse;margin:.6em 0 1em;font-size:.92em}
th,td{border:1px solid #d0d7de;padding:.3em .6em;text-align:right}th{background:#f0f3f6}
td:first-child,th:first-child{text-align:left}
caption{caption-side:top;text-align:left;font-weight:600;padding:.3em 0}
figure{display:inline-block;width:calc(50% - 1.5em);min-width:320px;max-width:640px;margin:.5em 1em .5em 0;vertical-align:top}
figure img{width:100%;border:1px solid #d0d7de}figcaption{font-size:.85em;color:#57606a}
p.note{color:#57606a;font-size:.9em}p.missing{color:#9a6700;background:#fff8c5;padding:.4em .6em;border-radius:4px}
.tnote{color:#57606a;font-size:.85em;margin-top:-.6em}
"""


def to_html(page: Page) -> str:
    """One self-contained HTML5 document."""
    e = html.escape
    out = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
           f'<meta name="generator" content="{e(page.generator)}">',
           f'<meta name="binpick-schema" content="{SCHEMA} {SCHEMA_VERSION}">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{e(page.title)}</title>", f"<style>{_CSS}</style>", "</head>", "<body>",
           f"<header><h1>{e(page.title)}</h1><p>{e(page.subtitle)}</p></header>", "<nav>"]
    out += [f'<a href="#{e(s.id)}">{e(s.title)}</a>' for s in page.sections]
    out += ["</nav>", "<main>"]
    for s in page.sections:
        out.append(f'<section id="{e(s.id)}"><h2>{e(s.title)}</h2>')
        for b in s.blocks:
            if isinstance(b, Paragraph):
                cls = "" if b.kind == "text" else f' class="{b.kind}"'
                out.append(f"<p{cls}>{e(b.text)}</p>")
            elif isinstance(b, Table):
                out.append(f"<table><caption>{e(b.caption)}</caption><thead><tr>"
                           + "".join(f"<th>{e(h)}</th>" for h in b.header) + "</tr></thead><tbody>")
                out += ["<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in b.rows]
                out.append("</tbody></table>")
                if b.note:
                    out.append(f'<p class="tnote">{e(b.note)}</p>')
            else:
                data = base64.b64encode(b.png).decode("ascii")
                out.append(f'<figure><img src="data:image/png;base64,{data}" alt="{e(b.caption)}">'
                           f"<figcaption>{e(b.caption)}</figcaption></figure>")
        out.append("</section>")
    out += ["</main>", "</body>", "</html>", ""]
    return "\n".join(out)


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def to_markdown(page: Page, files_dir: str) -> str:
    """Markdown with pipe tables; figure i is `files_dir/<name>` (relative to the .md file)."""
    out = [f"# {page.title}", "", page.subtitle, "",
           "Sections: " + ", ".join(f"[{s.title}](#{s.id})" for s in page.sections), ""]
    for s in page.sections:
        out += [f'<a id="{s.id}"></a>', "", f"## {s.title}", ""]
        for b in s.blocks:
            if isinstance(b, Paragraph):
                out += [f"> {b.text}" if b.kind == "missing" else (f"*{b.text}*" if b.kind == "note" else b.text), ""]
            elif isinstance(b, Table):
                out += [f"**{b.caption}**", "", "| " + " | ".join(_md_cell(h) for h in b.header) + " |",
                        "|" + "|".join(" --- " for _ in b.header) + "|"]
                out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in b.rows]
                out += [""] + ([f"*{b.note}*", ""] if b.note else [])
            else:
                out += [f"![{b.caption}]({files_dir}/{b.name})", "", f"*{b.caption}*", ""]
    return "\n".join(out).rstrip("\n") + "\n"
