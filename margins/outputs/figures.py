"""Figures of the HTML pages (report.html, sensitivity.html): matplotlib without a display,
rendered at twice the shown size (sharp tick labels on high-density screens)
and embedded as base64 PNG, so each page stays one self-contained file."""

from __future__ import annotations

import base64
import html
import io
import struct

FIG_DPI = 90            # the shown size: inches x FIG_DPI CSS pixels
SCALE = 2               # rendered at SCALE x FIG_DPI


def new_figure(w: float, h: float):
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h), dpi=FIG_DPI)


def png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI * SCALE)
    return buf.getvalue()


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) in pixels from a PNG's header."""
    return struct.unpack(">II", data[16:24])


def img_tag(data: bytes, alt: str, attrs: str = "") -> str:
    """An <img> of PNG bytes shown at 1 / SCALE of its pixels (its figure's size at FIG_DPI)."""
    w, h = png_size(data)
    return (f'<img {attrs}alt="{html.escape(alt)}" width="{w // SCALE}" height="{h // SCALE}" '
            f'src="data:image/png;base64,{base64.b64encode(data).decode("ascii")}">')
