"""The report's figures as PNG bytes: matplotlib's Agg backend (no pyplot global state, no display),
and the run's own images scaled down for the page."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

from binpick_cli.errors import InputError


def _figure(size=(6.4, 3.6)):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", metadata={"Software": None})  # no version string: same run, same bytes
    return buf.getvalue()


def image_png(path: Path, max_width_px: int) -> bytes:
    """The image at `path` as PNG bytes, scaled (area interpolation) to at most `max_width_px` wide."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("not a readable image", file=path)
    h, w = img.shape[:2]
    if w > max_width_px:
        img = cv2.resize(img, (max_width_px, max(1, round(h * max_width_px / w))), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".png", img)
    if not ok:  # pragma: no cover - cv2 encodes any 8-bit BGR image
        raise InputError("could not be encoded as PNG", file=path)
    return data.tobytes()


def histogram(values: Sequence[float], bins: int, xlabel: str, title: str, vline: float | None = None,
              vline_label: str = "") -> bytes:
    fig, ax = _figure()
    if len(values):
        ax.hist(values, bins=bins, color="tab:blue", alpha=0.85)
    else:
        ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
    if vline is not None:
        ax.axvline(vline, color="tab:red", linestyle="--", label=vline_label)
        ax.legend()
    ax.set(xlabel=xlabel, ylabel="count", title=title)
    ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def bars(labels: Sequence[str], values: Sequence[float], ylabel: str, title: str, horizontal: bool = True) -> bytes:
    fig, ax = _figure((6.4, max(2.4, 0.35 * len(labels) + 1.2)) if horizontal else (6.4, 3.6))
    if horizontal:
        ax.barh(list(labels)[::-1], list(values)[::-1], color="tab:orange")
        ax.set(xlabel=ylabel, title=title)
        ax.grid(axis="x", alpha=0.3)
    else:
        ax.bar(list(labels), list(values), color="tab:orange")
        ax.set(ylabel=ylabel, title=title)
        ax.grid(axis="y", alpha=0.3)
    return _png(fig)


def curves(x: Sequence[float], series: dict[str, Sequence[float]], xlabel: str, ylabel: str, title: str,
           ylim: tuple[float, float] | None = None) -> bytes:
    fig, ax = _figure()
    for name, y in series.items():
        # markers where there are few points: a one-epoch run is a dot, not an empty axis
        ax.plot(list(x), list(y), linewidth=2, label=name, marker="o" if len(x) < 30 else None)
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    if ylim is not None:
        ax.set_ylim(*ylim)
    if series:
        ax.legend()
    ax.grid(alpha=0.3)
    return _png(fig)
