"""Progress bars that keep log files small: redrawn live on a terminal, at most every
`TQDM_MININTERVAL` seconds (default 30) when stderr goes to a file."""

from __future__ import annotations

import functools
import math
import os
import sys
from typing import Any

from tqdm.auto import tqdm as _tqdm

LOG_INTERVAL_S = 30.0


@functools.cache
def log_interval() -> float:
    """`TQDM_MININTERVAL` in seconds; a value that is not a finite number >= 0 is ignored
    with one warning (a progress bar is never a reason to stop a run)."""
    raw = os.environ.get("TQDM_MININTERVAL")
    if raw is None:
        return LOG_INTERVAL_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        print(f"d2bc: warning: TQDM_MININTERVAL={raw!r} is not a number of seconds >= 0; "
              f"using {LOG_INTERVAL_S:g}", file=sys.stderr)  # fmt: skip
        return LOG_INTERVAL_S
    return value


def tqdm(*args: Any, **kwargs: Any) -> _tqdm:
    if not sys.stderr.isatty():
        kwargs.setdefault("mininterval", log_interval())
        kwargs.setdefault("maxinterval", max(kwargs["mininterval"], 10.0))
    return _tqdm(*args, **kwargs)
