"""What a command loads before it works: the parser imports every experiment's option
table, so a module an option table reaches must not import the slow parts of SciPy
(scipy.stats, scipy.integrate: about 1.5 s together) at import time."""

from __future__ import annotations

import subprocess
import sys

SLOW = ("scipy.stats", "scipy.integrate", "rerun", "matplotlib", "numba")


def test_building_the_parser_imports_none_of_the_slow_modules():
    code = (
        "import sys\n"
        "from sim.cli import build_parser\n"
        "build_parser()\n"
        f"print(' '.join(m for m in {SLOW!r} if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "", proc.stdout
