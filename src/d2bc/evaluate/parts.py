"""The finished pieces of a long evaluation stage, one file each, so a killed stage resumes
where it stopped instead of starting over.

The junction probes (`d2bc probe`, and `evaluate` of a preset with `probe` or
`closed_loop_probe`) measure one (checkpoint, town) at a time, for minutes each; a preset's
evaluation holds dozens. Each finished one is written as

    OUT/parts/<run>-epoch_NNNN-<town>-<where>.json    {"fingerprint": ..., "payload": {...}}

(`where`: 8 hex digits of the checkpoint's path, since the run folders of two seeds' outputs
share their names), and the stage's tables and pages are built from the pieces once they are
all there. A piece is reused only for the
same `fingerprint` (the checkpoint's weights and every setting that decides the result); a
piece from other weights or settings is refused, never silently reused or overwritten.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from d2bc.errors import D2BCError
from d2bc.evaluate.sweep import Checkpoint
from d2bc.files import atomic_write_bytes, read_json, remove_leftovers


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as JSON numbers and lists."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def piece_key(ckpt: Checkpoint, town: str) -> str:
    """A (checkpoint, town)'s file name in the parts folder: readable, and apart for two run
    folders of one name."""
    where = hashlib.sha256(str(Path(ckpt.path).resolve()).encode()).hexdigest()[:8]
    return f"{ckpt.run}-epoch_{ckpt.epoch:04d}-{town}-{where}"


class Parts:
    """The pieces in `folder` (created on the first `put`); `what` names the stage in errors."""

    def __init__(self, folder: Path, what: str) -> None:
        self.folder, self.what = folder, what
        remove_leftovers(folder)  # a piece a kill left half-written

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.json"

    def get(self, key: str, fingerprint: str) -> dict | None:
        """The payload finished for this fingerprint, None if there is none yet; an error if
        the piece there came from other weights or settings."""
        path = self.path(key)
        if not path.is_file():
            return None
        piece = read_json(path, f"finished piece of the {self.what}")
        if not isinstance(piece, dict) or not isinstance(piece.get("payload"), dict):
            raise D2BCError(f"{path}: not a piece d2bc wrote (expected fingerprint and payload); "
                            "delete it to measure that checkpoint again")  # fmt: skip
        if piece.get("fingerprint") != fingerprint:
            raise D2BCError(
                f"{path}: holds the {self.what} of that checkpoint and town from other weights "
                "or settings (samples, window, seed, preset, inference precision); write into "
                "a new --out, or delete that file to measure it again"
            )
        return piece["payload"]

    def put(self, key: str, fingerprint: str, payload: dict) -> dict:
        """Write a finished piece; returns the payload as it will be read back (numpy as
        plain numbers and lists), so a resumed stage writes what an uninterrupted one does."""
        self.folder.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"fingerprint": fingerprint, "payload": payload}, default=_plain)
        atomic_write_bytes(self.path(key), (text + "\n").encode())
        return json.loads(text)["payload"]

    def resume(
        self, todo: Sequence[tuple[str, str]], measure: Callable[[int], dict]
    ) -> Iterator[dict]:
        """Each of `todo`'s (key, fingerprint) payloads in order (keys from `piece_key`): a finished
        one read, the others measured (`measure(i)`) and written as each ends. Every finished
        piece is checked here, so a piece from other settings is refused before any work."""
        found = [self.get(key, wanted) for key, wanted in todo]

        def pieces() -> Iterator[dict]:
            for i, ((key, wanted), piece) in enumerate(zip(todo, found, strict=True)):
                if piece is None:
                    piece = self.put(key, wanted, measure(i))
                yield piece

        return pieces()
