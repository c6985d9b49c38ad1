"""Colours of every recording, each with one meaning.

Two families that never share a hue: the *interfaces* (violet, magenta, blues, cyan) and
the *states and events* (go green, stop red, collision red with a cross, timed-out orange,
arrived grey). Truth is white, the obstacle's estimate yellow, the conflict zone a neutral
dark grey, so that no interface can be read as go, stop, a collision or an error.
The viewer's background is dark: every colour is bright enough to read on it (the figures
of `viz.figures.paper`, made for white paper, use their own palette).
"""

from __future__ import annotations

import numpy as np

RGB = tuple[int, int, int]

# Interfaces, by kind (budget:0.3 and budget:0.7 share one colour).
INTERFACE_COLORS: dict[str, RGB] = {
    "independence": (240, 80, 200),  # magenta
    "empirical": (165, 125, 255),  # violet
    "oracle": (85, 190, 240),  # sky blue
    "robust": (80, 120, 255),  # blue
    "conformal": (0, 210, 215),  # cyan
    "budget": (205, 185, 255),  # lavender
}
COLOR_WORDS = {  # for the keys
    "independence": "magenta",
    "empirical": "violet",
    "oracle": "sky blue",
    "robust": "blue",
    "conformal": "cyan",
    "budget": "lavender",
}
FALLBACK_COLORS: list[RGB] = [(255, 175, 220), (200, 220, 255), (230, 200, 255)]

# States and events (RGB); the same in the worlds, the decision chart and the key.
GO: RGB = (67, 176, 71)
STOP: RGB = (229, 57, 53)
ARRIVED: RGB = (150, 150, 150)
TIMED_OUT: RGB = (255, 152, 0)
COLLISION: RGB = (255, 45, 45)

TRUTH: RGB = (240, 240, 240)  # the true obstacle and the true error law
ESTIMATE: RGB = (255, 225, 80)  # what the estimators publish
ZONE = (62, 62, 62)  # conflict zone fill (opaque: see marks.hatch)
ZONE_EDGE: RGB = (200, 200, 200)
ALPHA: RGB = (200, 200, 200)  # the risk threshold and other references
TEXT: RGB = (200, 200, 200)
AXIS: RGB = (150, 150, 150)
GRID: RGB = (55, 55, 55)
LANE: RGB = (95, 95, 95)

STATES = ("go", "stop", "arrived", "timed out")
STATE_COLORS: dict[str, RGB] = {
    "go": GO,
    "stop": STOP,
    "arrived": ARRIVED,
    "timed out": TIMED_OUT,
}


def interface_color(interface: str, i: int = 0) -> RGB:
    """Display colour of an interface (by kind; unknown kinds take a fallback by index)."""
    kind = interface.partition(":")[0]
    return INTERFACE_COLORS.get(kind, FALLBACK_COLORS[i % len(FALLBACK_COLORS)])


def rgba32(color: tuple) -> int:
    """0xRRGGBBAA of an RGB(A) tuple (StateConfiguration takes packed colours)."""
    r, g, b, *a = color
    return (r << 24) | (g << 16) | (b << 8) | (a[0] if a else 255)


def packed(color: tuple, n: int) -> np.ndarray:
    """A colour for each of n rows, packed (the fastest form for the SDK to convert)."""
    return np.full(n, rgba32(color), dtype=np.uint32)
