"""The "did you mean" hint of every unknown-name error (envs, algorithms, config keys, env arguments)."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


def did_you_mean(name: str, choices: Iterable[str], prefix: str = "") -> str:
    """``"; did you mean 'x'?"`` for the closest of ``choices`` (shown with ``prefix``), or ``""``."""
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f"; did you mean {prefix + close[0]!r}?" if close else ""
