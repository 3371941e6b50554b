"""The run report of `binpick report` (`binpick.report` v1): OUT.html, one self-contained page;
OUT.md beside it with the same sections and tables, its figures in OUT-stem_files/; and the
provenance sidecar OUT.html.meta.json. FORMATS.md has the layout.

The HTML carries `<meta name="binpick-schema" content="binpick.report 1">`, one `<section id=...>`
per entry of SECTIONS in that order, and only inline images (`data:image/png;base64,...`): nothing
outside the file is referenced, so it can be mailed or archived as is.
"""

from __future__ import annotations

import base64
import binascii
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

from binpick_cli.errors import InputError
from binpick_cli.formats.atomic import atomic_dir, atomic_file, write_json
from binpick_cli.report.page import SCHEMA, SCHEMA_VERSION, Page, to_html, to_markdown

SECTIONS = ("overview", "dataset", "model", "accuracy", "latency", "poses", "grasps", "simulation")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def companions(out: str | Path) -> tuple[Path, Path, Path]:
    """(OUT.md, OUT-stem_files/, OUT.meta.json) of the report OUT.html."""
    out = Path(out)
    return out.with_suffix(".md"), out.with_name(f"{out.stem}_files"), out.with_name(out.name + ".meta.json")


class _Scan(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.meta: dict[str, str] = {}
        self.sections: list[str] = []
        self.images: list[str] = []
        self.links: list[str] = []  # every src / href that is not an in-page anchor

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "meta" and "name" in a:
            self.meta[a["name"]] = a.get("content", "")
        elif tag == "section" and "id" in a:
            self.sections.append(a["id"])
        if tag == "img":
            self.images.append(a.get("src", ""))
        for key in ("src", "href"):
            if key in a and tag != "img" and not a[key].startswith("#"):
                self.links.append(a[key])


def validate_html(text: str, source: str | Path) -> dict[str, Any]:
    """Check a report page; return {generator, sections, images}. Raises InputError naming the first
    bad field (`meta binpick-schema`, `section <id>`, `img[i].src`, `link`)."""
    scan = _Scan()
    scan.feed(text)
    want = f"{SCHEMA} {SCHEMA_VERSION}"
    got = scan.meta.get("binpick-schema")
    if got != want:
        raise InputError(f"expected {want!r}, got {got!r}", file=source, field="meta binpick-schema")
    for sid in SECTIONS:
        if sid not in scan.sections:
            raise InputError("missing", file=source, field=f"section {sid}")
    if scan.sections != list(SECTIONS):
        raise InputError(f"expected sections {', '.join(SECTIONS)} in that order, got {', '.join(scan.sections)}",
                         file=source, field="section")
    prefix = "data:image/png;base64,"
    for i, src in enumerate(scan.images):
        if not src.startswith(prefix):
            raise InputError(f"expected an inline PNG ({prefix}...), got {src[:40]!r}", file=source,
                             field=f"img[{i}].src")
        try:
            data = base64.b64decode(src[len(prefix):], validate=True)
        except (binascii.Error, ValueError):
            raise InputError("not valid base64", file=source, field=f"img[{i}].src") from None
        if not data.startswith(PNG_MAGIC):
            raise InputError("not a PNG", file=source, field=f"img[{i}].src")
    if scan.links:
        raise InputError(f"the page must be self-contained, found a reference to {scan.links[0]!r}",
                         file=source, field="link")
    return {"generator": scan.meta.get("generator", ""), "sections": scan.sections, "images": len(scan.images)}


def load(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read ({exc})", file=path) from None
    return validate_html(text, path)


def save(out: str | Path, page: Page, meta: dict) -> None:
    """Write the figures folder (with meta.json, so a later run may replace it), the Markdown, the
    sidecar and last the HTML, each atomically; the HTML is validated before anything is written."""
    out = Path(out)
    md_path, files_dir, meta_path = companions(out)
    text = to_html(page)
    validate_html(text, out)
    names = [f.name for f in page.figures()]
    if len(set(names)) != len(names):
        raise ValueError(f"figure names repeat: {sorted(n for n in set(names) if names.count(n) > 1)}")
    # the old page goes first: an interrupted run then leaves no HTML beside newer companions
    out.unlink(missing_ok=True)
    with atomic_dir(files_dir) as tmp:
        for fig in page.figures():
            (tmp / fig.name).write_bytes(fig.png)
        write_json(tmp / "meta.json", meta)
    with atomic_file(md_path) as fh:
        fh.write(to_markdown(page, files_dir.name))
    write_json(meta_path, meta)
    with atomic_file(out) as fh:
        fh.write(text)
