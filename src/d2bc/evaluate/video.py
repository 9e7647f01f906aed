"""Rollout videos: MP4 (H.264 through imageio-ffmpeg, whose wheel ships an ffmpeg binary: the
`video` extra) or GIF (Pillow), written frame by frame.

    with video_writer(path, "mp4", fps=10) as write:
        write(frame)                      # (H, W, 3) uint8, the same size every frame

MP4 keeps every step at the control rate (10 Hz) in a few hundred KB; a GIF keeps at most
`MAX_GIF_FRAMES` frames (every k-th step), palettised, and is several times larger. `auto`
takes MP4 where imageio-ffmpeg is installed, else GIF.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np

from d2bc.errors import D2BCError
from d2bc.files import atomic_path

FORMATS = ("auto", "mp4", "gif")
MAX_GIF_FRAMES = 300


def resolve_format(kind: str) -> str:
    """'mp4' or 'gif' for a requested format; an error, before any work, for an MP4 that
    cannot be written here."""
    if kind not in FORMATS:
        raise D2BCError(f"--video {kind!r}: expected one of {', '.join(FORMATS)}")
    has_ffmpeg = importlib.util.find_spec("imageio_ffmpeg") is not None
    if kind == "auto":
        return "mp4" if has_ffmpeg else "gif"
    if kind == "mp4" and not has_ffmpeg:
        raise D2BCError("--video mp4 needs imageio-ffmpeg: pip install 'd2bc[video]' (or pip "
                        "install imageio-ffmpeg), or give --video gif")  # fmt: skip
    return kind


@contextmanager
def video_writer(
    path: Path, kind: str, fps: float = 10.0, total_frames: int | None = None
) -> Iterator[Callable[[np.ndarray], None]]:
    """A function that takes one frame at a time; the file appears whole when the block ends
    (atomically: a kill leaves no torn video). `total_frames` (an upper bound) lets a GIF pick
    its stride."""
    kind = resolve_format(kind)
    with atomic_path(path) as tmp:
        if kind == "mp4":
            yield from _mp4(tmp, fps)
        else:
            yield from _gif(tmp, fps, total_frames)


def _mp4(path: Path, fps: float) -> Iterator[Callable[[np.ndarray], None]]:
    import imageio_ffmpeg

    writer = None

    def write(frame: np.ndarray) -> None:
        nonlocal writer
        frame = _even(np.ascontiguousarray(frame, np.uint8))
        if writer is None:
            height, width = frame.shape[:2]
            writer = imageio_ffmpeg.write_frames(
                str(path), (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                output_params=["-f", "mp4"], macro_block_size=1, quality=7,
            )  # fmt: skip
            writer.send(None)
        writer.send(frame)

    try:
        yield write
    finally:
        if writer is not None:
            writer.close()
    if writer is None:
        raise D2BCError(f"{path}: no frame to write")


def _even(frame: np.ndarray) -> np.ndarray:
    """H.264 in yuv420p needs even sides: pad one edge row or column where odd."""
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge") if h % 2 or w % 2 else frame


def _gif(path: Path, fps: float, total: int | None) -> Iterator[Callable[[np.ndarray], None]]:
    from PIL import Image

    stride = max(1, -(-(total or 0) // MAX_GIF_FRAMES))
    frames: list[Image.Image] = []
    count = 0

    def write(frame: np.ndarray) -> None:
        nonlocal count
        if count % stride == 0:  # kept palettised (1 byte per pixel) until saved
            image = Image.fromarray(np.asarray(frame, np.uint8))
            frames.append(image.quantize(64, method=Image.Quantize.FASTOCTREE))
        count += 1

    yield write
    if not frames:
        raise D2BCError(f"{path}: no frame to write")
    frames[0].save(path, format="GIF", save_all=True, append_images=frames[1:],
                   duration=round(1000 * stride / fps), loop=0, optimize=True)  # fmt: skip


WATCHABLE_PX = 384  # films are enlarged (nearest neighbour) to at least this height


def enlarged(frame: np.ndarray, at_least: int = WATCHABLE_PX) -> np.ndarray:
    """`frame` (H, W, C) repeated an integer number of times along both axes to at least
    `at_least` pixels high: a 48 px BEV becomes 384 px, each pixel kept sharp."""
    zoom = max(1, -(-at_least // frame.shape[0]))
    return frame if zoom == 1 else np.repeat(np.repeat(frame, zoom, 0), zoom, 1)


class RolloutVideos:
    """A `rollouts.rollout(watch=...)` hook that films the first `count` cars of a vector of
    rollouts, each from its first step until it ends, into `folder/<name>-<i>.<kind>` (the
    frames the environment renders, at the policy's resolution, enlarged to WATCHABLE_PX so a
    person can watch them; watching changes nothing in the rollouts)."""

    def __init__(self, folder: Path, name: str, count: int, kind: str = "auto") -> None:
        self.folder, self.name, self.count = folder, name, count
        self.kind = resolve_format(kind)
        self._stack = ExitStack()
        self._writers: dict[int, Callable[[np.ndarray], None]] = {}
        self._ended: set[int] = set()
        self.paths: list[Path] = []

    def wrap(self, decide, envs):
        self.folder.mkdir(parents=True, exist_ok=True)
        return decide

    def on_step(self, t: int, frames: np.ndarray, done: np.ndarray) -> None:
        for i in range(min(self.count, len(frames))):
            if i in self._ended:
                continue
            if i not in self._writers:
                path = self.folder / f"{self.name}-{i}.{self.kind}"
                self.paths.append(path)
                self._writers[i] = self._stack.enter_context(video_writer(path, self.kind))
            self._writers[i](enlarged(frames[i]))
            if done[i]:
                self._ended.add(i)

    def close(self) -> None:
        self._stack.close()


class Watchers:
    """Several `rollout(watch=...)` hooks as one (each wraps the decision in turn)."""

    def __init__(self, *watchers) -> None:
        self.watchers = [w for w in watchers if w is not None]

    def wrap(self, decide, envs):
        for w in self.watchers:
            decide = w.wrap(decide, envs)
        return decide

    def on_step(self, t: int, frames: np.ndarray, done: np.ndarray) -> None:
        for w in self.watchers:
            w.on_step(t, frames, done)
