"""Colours of every recording, each with one meaning.

Two families that never share a hue: the *interfaces*, spread over the hues the states
leave free (lime, teal, sky, blue, indigo, purple, pink: neighbours apart in hue or in
lightness), and the *states and events*: go green (committed, a pale
green: it goes whatever the risk), stop red, timed out orange, arrived grey, and a
collision a yellow cross on a black outline (a shape as well as a colour, never red).
Truth is white, the obstacle's estimate grey, the conflict zone a neutral dark grey.
Okabe-Ito's and Tableau's orange, vermillion and green are taken by the states here, so
the interfaces take the rest of the circle. The viewer's background is dark: every colour
is bright enough to read on it (the figures of `viz.figures.paper`, made for white paper,
use their own palette).
"""

from __future__ import annotations

import numpy as np

RGB = tuple[int, int, int]

# Interfaces, by kind (budget:0.3 and budget:0.7 share one colour).
INTERFACE_COLORS: dict[str, RGB] = {
    "independence": (255, 100, 200),  # pink
    "empirical": (70, 150, 255),  # blue
    "oracle": (0, 210, 190),  # teal
    "robust": (150, 130, 255),  # indigo
    "conformal": (150, 230, 70),  # lime
    "budget": (205, 110, 255),  # purple
    "tracker": (150, 215, 255),  # sky: lighter than blue and teal, between them
}
COLOR_WORDS = {  # for the keys
    "independence": "pink",
    "empirical": "blue",
    "oracle": "teal",
    "robust": "indigo",
    "conformal": "lime",
    "budget": "purple",
    "tracker": "sky",
}
FALLBACK_COLORS: list[RGB] = [(255, 175, 220), (200, 220, 255), (230, 200, 255)]

# States and events (RGB); the same in the worlds, the decision chart and the key.
GO: RGB = (60, 190, 90)
COMMITTED: RGB = (165, 225, 180)
STOP: RGB = (230, 50, 50)
ARRIVED: RGB = (130, 130, 130)
TIMED_OUT: RGB = (255, 150, 0)
COLLISION: RGB = (255, 225, 0)
COLLISION_EDGE: RGB = (0, 0, 0)

TRUTH: RGB = (245, 245, 245)  # the true obstacle and the true error law
ESTIMATE: RGB = (175, 175, 175)  # what the estimators publish
ZONE = (62, 62, 62)  # conflict zone fill (opaque: see marks.hatch)
ZONE_EDGE: RGB = (200, 200, 200)
ALPHA: RGB = (200, 200, 200)  # the risk threshold and other references
TEXT: RGB = (200, 200, 200)
AXIS: RGB = (150, 150, 150)
GRID: RGB = (55, 55, 55)
LANE: RGB = (95, 95, 95)

STATES = ("go", "committed", "stop", "arrived", "timed out")
STATE_COLORS: dict[str, RGB] = {
    "go": GO,
    "committed": COMMITTED,
    "stop": STOP,
    "arrived": ARRIVED,
    "timed out": TIMED_OUT,
}


def color_word(interface: str) -> str:
    """The colour's name of an interface, for the keys."""
    return COLOR_WORDS.get(interface.partition(":")[0], "pale pink")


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
