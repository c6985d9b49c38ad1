"""The PNG encoder of the figures: one draw gives savefig's pixels."""

from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from viz.figures.png import to_png


def _figure(facecolor="white") -> Figure:
    fig = Figure(figsize=(4.0, 2.5), layout="constrained", facecolor=facecolor)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    x = np.linspace(0.0, 1.0, 50)
    axes[0].plot(x, x**2, marker="o", label="a long label to lay out")
    axes[0].set_ylabel("a y label that needs room")
    axes[1].errorbar(x[::5], x[::5], yerr=0.1, fmt="s")
    axes[1].set_title("a title")
    axes[0].legend()
    fig.suptitle("suptitle")
    return fig


def _pixels(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))


def _savefig(fig: Figure, dpi: float) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def test_one_draw_gives_the_pixels_of_savefig_and_an_opaque_figure_is_rgb():
    png = to_png(_figure(), 150)
    assert Image.open(io.BytesIO(png)).mode == "RGB"
    assert np.array_equal(_pixels(png), _pixels(_savefig(_figure(), 150)))


def test_a_figure_with_transparency_keeps_its_alpha():
    png = to_png(_figure(facecolor="none"), 100)
    assert Image.open(io.BytesIO(png)).mode == "RGBA"
    assert np.array_equal(_pixels(png), _pixels(_savefig(_figure(facecolor="none"), 100)))


def test_the_bytes_are_the_same_every_time():
    assert to_png(_figure(), 120) == to_png(_figure(), 120)
