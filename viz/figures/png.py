"""A figure as PNG bytes: drawn once, encoded without metadata (the same bytes every run)."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image


def to_png(fig: Figure, dpi: float) -> bytes:
    """The figure rendered by Agg at `dpi`, as PNG bytes.

    One draw: the figure's layout engine runs inside it, so the pixels are those of
    `fig.savefig(format="png", dpi=dpi)`, which draws once more beforehand to lay the
    figure out. An opaque figure (alpha 255 everywhere, as every figure here is) is
    stored as RGB, which loses nothing.
    """
    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    pixels = rgba[..., :3] if bool((rgba[..., 3] == 255).all()) else rgba
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels)).save(buffer, format="png")
    return buffer.getvalue()
