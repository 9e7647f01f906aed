"""Progress bars that keep log files small: redrawn live on a terminal, at most every
`TQDM_MININTERVAL` seconds (default 30) when stderr goes to a file."""

from __future__ import annotations

import os
import sys
from typing import Any

from tqdm.auto import tqdm as _tqdm

LOG_INTERVAL_S = 30.0


def tqdm(*args: Any, **kwargs: Any) -> _tqdm:
    if not sys.stderr.isatty():
        kwargs.setdefault("mininterval", float(os.environ.get("TQDM_MININTERVAL", LOG_INTERVAL_S)))
        kwargs.setdefault("maxinterval", max(kwargs["mininterval"], 10.0))
    return _tqdm(*args, **kwargs)
