"""The one exception that means bad input: the command line reports it in one line, exit 2.

Beside it, the one function that makes text safe to print (`shown`): every line composim
writes for people (an error, a status or progress line, the audit's tables) passes the
text it did not write itself (a path, an option's value, a label from a log) through it.
"""

from __future__ import annotations

import re

# What a terminal or an editor acts on instead of showing: C0 and C1 controls (escape
# sequences, line breaks, tabs), DEL, the line and paragraph separators, the zero-width
# characters that make two labels look alike, and the bidirectional controls that reorder
# what is shown ("Trojan Source").
_UNSHOWN = re.compile(r"[\x00-\x1f\x7f-\x9f\u061c\u200b-\u200f\u2028-\u202e\u2060-\u2069\ufeff]")


class UsageError(Exception):
    """Bad input from the user: reported as one line and exit status 2."""


def shown(text) -> str:
    """`text` with every character a terminal would act on written as its Python escape
    (``\\x1b``, ``\\n``, ``\\u202e``): text from a user (paths, values, labels and column
    names of a log) is displayed, never obeyed, and stays on its line."""
    return _UNSHOWN.sub(lambda m: m.group().encode("unicode_escape").decode("ascii"), str(text))
