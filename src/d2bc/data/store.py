"""Append-only zarr (v3) store of expert episodes, crash-safe by construction.

    store.zarr/
      zarr.json          group attributes: format, version, spec, metadata
      data/obs           (N, H, W) or (N, H, W, C) uint8 frames, chunked and compressed
      data/action        (N, action_dim) float32, in environment units
      data/<extra>       (N, ...) float32 per-step extras (pose, speed, reward, ...)
      meta/episode_ends  (E,) int64 cumulative step counts: the commit record

An episode becomes part of the store only when its end is appended to `meta/episode_ends`,
after its steps were written. A crash in between leaves steps past the last recorded end;
readers ignore them and the next append overwrites them, so finished episodes always survive.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from d2bc.errors import D2BCError

FORMAT = "d2bc-episodes"
FORMAT_VERSION = 1
CHUNK_BYTES = 4 * 2**20


@dataclass
class StoreSpec:
    """What one step holds: frame shape, action names and bounds, extras' shapes."""

    env_id: str
    obs_shape: tuple[int, ...]  # (H, W) grayscale or (H, W, C) colour
    action_names: tuple[str, ...]
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    extras: dict[str, tuple[int, ...]] = field(default_factory=dict)
    control_hz: float | None = None

    def validate(self, source: str) -> None:
        if len(self.obs_shape) not in (2, 3):
            raise D2BCError(f"{source}: obs_shape {self.obs_shape} must be (H, W) or (H, W, C)")
        n = len(self.action_names)
        if not (len(self.action_low) == len(self.action_high) == n):
            raise D2BCError(
                f"{source}: action_names, action_low and action_high must have equal lengths"
            )

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["extras"] = {k: list(v) for k, v in self.extras.items()}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str) -> StoreSpec:
        try:
            spec = cls(
                env_id=d["env_id"],
                obs_shape=tuple(d["obs_shape"]),
                action_names=tuple(d["action_names"]),
                action_low=tuple(d["action_low"]),
                action_high=tuple(d["action_high"]),
                extras={k: tuple(v) for k, v in d.get("extras", {}).items()},
                control_hz=d.get("control_hz"),
            )
        except KeyError as exc:
            raise D2BCError(f"{source}: spec is missing field {exc.args[0]!r}") from exc
        spec.validate(source)
        return spec


class EpisodeStore:
    """Open with `EpisodeStore.create(...)` or `EpisodeStore.open(path)`."""

    def __init__(self, path: Path, group: zarr.Group, spec: StoreSpec) -> None:
        self.path = path
        self.group = group
        self.spec = spec

    # ----------------------------------------------------------------- creation / opening
    @classmethod
    def create(
        cls,
        path: str | Path,
        spec: StoreSpec,
        metadata: Mapping[str, Any] | None = None,
        overwrite: bool = False,
    ) -> EpisodeStore:
        path = Path(path)
        spec.validate(str(path))
        if path.exists() and not overwrite:
            raise D2BCError(f"{path}: already exists (open it to append, or pass overwrite)")
        group = zarr.open_group(str(path), mode="w")
        frame_bytes = int(np.prod(spec.obs_shape))
        compressor = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
        group.create_array(
            "data/obs",
            shape=(0, *spec.obs_shape),
            chunks=(max(1, CHUNK_BYTES // frame_bytes), *spec.obs_shape),
            dtype="uint8",
            compressors=compressor,
        )
        group.create_array(
            "data/action", shape=(0, spec.action_dim), chunks=(65536, spec.action_dim), dtype="f4"
        )
        for name, shape in spec.extras.items():
            group.create_array(
                f"data/{name}", shape=(0, *shape), chunks=(65536, *shape), dtype="f4"
            )
        group.create_array("meta/episode_ends", shape=(0,), chunks=(65536,), dtype="i8")
        group.attrs.update(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "spec": spec.to_dict(),
                "metadata": {
                    "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                    **dict(metadata or {}),
                },
            }
        )
        return cls(path, group, spec)

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> EpisodeStore:
        """Open and validate; `mode="a"` to append episodes."""
        path = Path(path)
        if not path.exists():
            raise D2BCError(f"{path}: no episode store here")
        try:
            group = zarr.open_group(str(path), mode=mode)
        except Exception as exc:  # zarr raises several types for a non-store folder
            raise D2BCError(f"{path}: not a zarr episode store ({exc})") from exc
        attrs = dict(group.attrs)
        if attrs.get("format") != FORMAT:
            raise D2BCError(
                f"{path}: attribute format is {attrs.get('format')!r}, expected {FORMAT!r}"
            )
        if attrs.get("format_version") != FORMAT_VERSION:
            raise D2BCError(
                f"{path}: format_version {attrs.get('format_version')!r} is not supported "
                f"(this d2bc reads {FORMAT_VERSION})"
            )
        spec = StoreSpec.from_dict(attrs.get("spec", {}), str(path))
        store = cls(path, group, spec)
        store._validate()
        return store

    def _array(self, name: str) -> zarr.Array:
        try:
            return self.group[name]
        except KeyError as exc:
            raise D2BCError(f"{self.path}: missing array {name!r}") from exc

    def _validate(self) -> None:
        ends = self._array("meta/episode_ends")[:]
        if ends.size and (np.any(np.diff(ends) <= 0) or ends[0] <= 0):
            raise D2BCError(f"{self.path}: meta/episode_ends must be strictly increasing and > 0")
        committed = int(ends[-1]) if ends.size else 0
        expected = {
            "data/obs": tuple(self.spec.obs_shape),
            "data/action": (self.spec.action_dim,),
            **{f"data/{k}": tuple(v) for k, v in self.spec.extras.items()},
        }
        for name, tail in expected.items():
            arr = self._array(name)
            if tuple(arr.shape[1:]) != tail:
                raise D2BCError(
                    f"{self.path}: {name} has per-step shape {tuple(arr.shape[1:])}, spec says {tail}"
                )
            if arr.shape[0] < committed:
                raise D2BCError(
                    f"{self.path}: {name} has {arr.shape[0]} steps but episode_ends records "
                    f"{committed}: the store is damaged"
                )

    # ----------------------------------------------------------------- reading
    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self.group.attrs.get("metadata", {}))

    def update_metadata(self, values: Mapping[str, Any]) -> None:
        """Merge `values` into the store's metadata (e.g. a collection's progress record)."""
        self.group.attrs["metadata"] = {**self.metadata, **dict(values)}

    @property
    def episode_ends(self) -> np.ndarray:
        return self._array("meta/episode_ends")[:].astype(np.int64)

    @property
    def num_episodes(self) -> int:
        return int(self._array("meta/episode_ends").shape[0])

    @property
    def num_steps(self) -> int:
        ends = self.episode_ends
        return int(ends[-1]) if ends.size else 0

    def read(self, name: str) -> np.ndarray:
        """All committed steps of `data/<name>` (obs, action or an extra) as one array."""
        return self._array(f"data/{name}")[: self.num_steps]

    def episode(self, index: int) -> dict[str, np.ndarray]:
        ends = self.episode_ends
        if not -len(ends) <= index < len(ends):
            raise D2BCError(f"{self.path}: episode {index} out of range (0..{len(ends) - 1})")
        index %= len(ends)
        start = int(ends[index - 1]) if index > 0 else 0
        stop = int(ends[index])
        names = ["obs", "action", *self.spec.extras]
        return {n: self._array(f"data/{n}")[start:stop] for n in names}

    def size_on_disk(self) -> int:
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())

    def summary(self) -> dict[str, Any]:
        ends = self.episode_ends
        lengths = np.diff(ends, prepend=0)
        return {
            "path": str(self.path),
            "format": f"{FORMAT} v{FORMAT_VERSION}",
            "env_id": self.spec.env_id,
            "episodes": len(ends),
            "steps": self.num_steps,
            "episode_length": {
                "min": int(lengths.min()) if lengths.size else 0,
                "mean": float(lengths.mean()) if lengths.size else 0.0,
                "max": int(lengths.max()) if lengths.size else 0,
            },
            "obs_shape": list(self.spec.obs_shape),
            "actions": {
                n: [lo, hi]
                for n, lo, hi in zip(
                    self.spec.action_names, self.spec.action_low, self.spec.action_high, strict=True
                )
            },
            "extras": {k: list(v) for k, v in self.spec.extras.items()},
            "control_hz": self.spec.control_hz,
            "size_on_disk_mb": round(self.size_on_disk() / 2**20, 2),
            "metadata": self.metadata,
        }

    # ----------------------------------------------------------------- writing
    def append_episodes(
        self,
        lengths: Sequence[int],
        obs: np.ndarray,
        action: np.ndarray,
        extras: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Append whole episodes (concatenated steps plus their lengths) and commit them.

        Steps are written first; recording their ends commits them. Validates shapes and
        dtypes before anything is written.
        """
        extras = dict(extras or {})
        lengths = [int(n) for n in lengths]
        total = sum(lengths)
        if not lengths or min(lengths) <= 0:
            raise D2BCError(f"{self.path}: episode lengths must be positive, got {lengths[:10]}")
        obs = np.asarray(obs)
        action = np.asarray(action, dtype=np.float32)
        if obs.dtype != np.uint8 or obs.shape != (total, *self.spec.obs_shape):
            raise D2BCError(
                f"{self.path}: obs must be uint8 of shape {(total, *self.spec.obs_shape)}, "
                f"got {obs.dtype} {obs.shape}"
            )
        if action.shape != (total, self.spec.action_dim):
            raise D2BCError(
                f"{self.path}: action must have shape {(total, self.spec.action_dim)}, got {action.shape}"
            )
        if set(extras) != set(self.spec.extras):
            raise D2BCError(
                f"{self.path}: extras {sorted(extras)} do not match the store's {sorted(self.spec.extras)}"
            )
        for name, shape in self.spec.extras.items():
            extras[name] = np.asarray(extras[name], dtype=np.float32)
            if extras[name].shape != (total, *shape):
                raise D2BCError(
                    f"{self.path}: extra {name!r} must have shape {(total, *shape)}, "
                    f"got {extras[name].shape}"
                )
        committed = self.num_steps
        for name, values in {"obs": obs, "action": action, **extras}.items():
            arr = self._array(f"data/{name}")
            if arr.shape[0] != committed:  # drop steps of an episode that never committed
                arr.resize((committed, *arr.shape[1:]))
            arr.append(values, axis=0)
        ends = committed + np.cumsum(lengths, dtype=np.int64)
        self._array("meta/episode_ends").append(ends)


class EpisodeWriter:
    """Buffers one episode in memory; `commit()` appends it to the store in one go.

    An exception before `commit()` discards only the unfinished episode.
    """

    def __init__(self, store: EpisodeStore) -> None:
        self.store = store
        self._steps: dict[str, list[np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self._steps.get("action", []))

    def add(self, obs: np.ndarray, action: Iterable[float], **extras: Any) -> None:
        for name, value in {"obs": obs, "action": action, **extras}.items():
            self._steps.setdefault(name, []).append(np.asarray(value))

    def commit(self) -> int:
        """Write the buffered episode; returns its length (0 if empty, nothing written)."""
        length = len(self)
        if length:
            obs = np.stack(self._steps.pop("obs"))
            action = np.stack(self._steps.pop("action"))
            extras = {k: np.stack(v) for k, v in self._steps.items()}
            self.store.append_episodes([length], obs, action, extras)
        self._steps = {}
        return length

    def discard(self) -> None:
        self._steps = {}
