"""The ``busy-crossing`` scene: a TOML file shipped with the package."""

from pathlib import Path

BUSY_CROSSING = Path(__file__).with_name("busy-crossing.toml")  # SPEC section 10's format
