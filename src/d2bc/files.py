"""Files every stage writes and reads: atomic writes, JSON documents, append-only JSON lines.

Writers replace a file in one rename, so a kill leaves the old file or the new one, plus at
worst a `.<name>.tmp<PID>` leftover that the next writer of that folder removes. Readers turn
unreadable files into one-line errors that name the file.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from d2bc.errors import D2BCError


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path beside `path` (same suffix) for a writer; renamed onto `path` when the
    block succeeds, removed when it fails, so `path` is only ever the old or the new file."""
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write via a temporary file and rename, so a crash never leaves a half-written file."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_json(path: Path, payload: Any) -> None:
    atomic_write_bytes(path, (json.dumps(payload, indent=2) + "\n").encode())


def read_json(path: Path, what: str = "JSON document") -> Any:
    """A JSON file's content, or an error naming the file and what it should hold."""
    if not path.is_file():
        raise D2BCError(f"{path}: missing (expected a {what})")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise D2BCError(f"{path}: not valid JSON ({exc}); expected a {what}") from exc


def read_jsonl(path: Path) -> tuple[list[dict[str, Any]], bool]:
    """The rows of a JSON-lines file and whether its last line was torn (a kill mid-append:
    that line is not returned). A bad line anywhere else is damage, and an error."""
    if not path.is_file():
        return [], False
    text = path.read_text(errors="replace")
    lines = text.split("\n")
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            if not isinstance(row, dict):
                raise ValueError("not an object")
            rows.append(row)
        except ValueError as exc:
            if number == len(lines):  # the unterminated last line
                return rows, True
            raise D2BCError(
                f"{path}: line {number} is not a JSON object ({exc}); expected one per line"
            ) from exc
    return rows, False


def append_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    """Append rows, durably (fsync) before returning."""
    with open(path, "a") as f:
        f.write("".join(json.dumps(row) + "\n" for row in rows))
        f.flush()
        os.fsync(f.fileno())


def rewrite_jsonl(path: Path, rows: list[dict[str, Any]]) -> None:
    atomic_write_bytes(path, "".join(json.dumps(row) + "\n" for row in rows).encode())


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(2**20), b""):
            digest.update(block)
    return digest.hexdigest()


def sha256_json(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def remove_leftovers(
    folder: Path, patterns: tuple[str, ...] = (".*.tmp*",), recursive: bool = False
) -> list[Path]:
    """Delete the `.<name>.tmp<PID>` files (or other `patterns`) a killed writer left in
    `folder` (and below it, if `recursive`); returns what was removed."""
    search = folder.rglob if recursive else folder.glob
    found = [p for pat in patterns for p in search(pat) if p.is_file()] if folder.is_dir() else []
    for path in found:
        path.unlink(missing_ok=True)
    return found


WRITER = ".d2bc-writer"  # inside a folder being written: who holds its lock (pid, command)
_held: dict[Path, int] = {}  # folder -> depth of this process's nested holds


@contextlib.contextmanager
def one_writer(folder: Path) -> Iterator[None]:
    """Hold an advisory lock (flock) on `folder`, created if missing, for the block: a second
    d2bc process that would write the same folder is refused with the holder's pid and command,
    instead of both interleaving their files. The kernel drops the lock when the holder dies
    (even by SIGKILL), so a stale `.d2bc-writer` never blocks anyone. Nested holds of one
    process are allowed; a folder the block created and left empty is removed again."""
    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    key = folder.resolve()
    if key in _held:
        _held[key] += 1
        try:
            yield
        finally:
            _held[key] -= 1
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise D2BCError(
            f"{folder}: another d2bc process is writing this folder ({_holder(folder)}); "
            "wait for it to finish, or write to another folder"
        ) from None
    _held[key] = 1
    holder = folder / WRITER
    try:
        program = Path(sys.argv[0]).name if sys.argv else "python"
        program = "python -m d2bc" if program == "__main__.py" else program
        command = " ".join([program, *sys.argv[1:]])
        holder.write_text(
            json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command})
        )
        yield
    finally:
        del _held[key]
        holder.unlink(missing_ok=True)
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
        if created and not any(folder.iterdir()):
            folder.rmdir()


def _holder(folder: Path) -> str:
    try:
        info = json.loads((folder / WRITER).read_text())
        return f"pid {info['pid']} on {info['host']}: {info['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "its holder did not say who it is"
