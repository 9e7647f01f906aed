"""Append-only zarr (v3) store of expert episodes, crash-safe by construction.

    store.zarr/
      zarr.json          group attributes: format, version, spec, metadata
      data/obs           (N, H, W) or (N, H, W, C) uint8 frames, chunked and compressed
      data/action        (N, action_dim) float32, in environment units
      data/<extra>       (N, ...) float32 per-step extras (pose, speed, reward, ...)
      meta/episode_ends  (>= E,) int64 cumulative step counts of the committed episodes
      zarr.json "committed"  {"episodes": E, "steps": S}: the commit record

zarr writes every file atomically (a temporary file, then a rename), but an append changes an
array's shape before its data, so a kill can leave any array longer than what was finished, a
tail of fill values included. An append therefore writes the steps, then the episode ends, and
commits them last by rewriting the group's attributes (one atomic file) with the new counts.
Readers see only the first E episodes; the next append overwrites what lies past them, so
finished episodes survive a kill at any point. Stores written before the commit record (d2bc
0.1) are read by their episode ends, a torn tail dropped.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from d2bc.errors import D2BCError
from d2bc.files import remove_leftovers, sha256_json

FORMAT = "d2bc-episodes"
FORMAT_VERSION = 1
CHUNK_BYTES = 4 * 2**20
# Leftovers of a killed writer: zarr's "<name>.<uuid>.partial" and d2bc's ".<name>.tmp<PID>".
TEMPORARY_PATTERNS = ("*.partial", ".*.tmp*")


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
        self._ends = np.zeros(0, np.int64)  # committed episode ends, set by create/open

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
                "committed": {"episodes": 0, "steps": 0},
                "every_chunk_written": True,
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
            hint = ""
            if attrs.get("format") is None and "meta" in group and "episode_ends" in group["meta"]:
                hint = (f"; it looks like a diffusion_policy replay buffer: `d2bc import "
                        f"diffusion-policy {path} --out STORE.zarr` reads it")  # fmt: skip
            raise D2BCError(
                f"{path}: attribute format is {attrs.get('format')!r}, expected {FORMAT!r}{hint}"
            )
        if attrs.get("format_version") != FORMAT_VERSION:
            raise D2BCError(
                f"{path}: format_version {attrs.get('format_version')!r} is not supported "
                f"(this d2bc reads {FORMAT_VERSION})"
            )
        spec = StoreSpec.from_dict(attrs.get("spec", {}), str(path))
        if mode != "r":
            remove_leftovers(path, TEMPORARY_PATTERNS, recursive=True)
        store = cls(path, group, spec)
        store._validate()
        return store

    def _array(self, name: str) -> zarr.Array:
        try:
            arr = self.group[name]
        except KeyError as exc:
            raise D2BCError(f"{self.path}: missing array {name!r}") from exc
        # Write all-zero chunks too (zarr skips them by default), so that a chunk file that is
        # not on disk always means damage.
        return arr.with_config({"write_empty_chunks": True})

    def _committed_ends(self) -> np.ndarray:
        """The ends of the committed episodes: the commit record's count of them, or (stores
        without one) the longest valid prefix of `meta/episode_ends`."""
        stored = self._array("meta/episode_ends")[:].astype(np.int64)
        record = self.group.attrs.get("committed")
        if record is None:
            valid = np.diff(stored, prepend=0) > 0
            return stored[: int(np.argmin(valid)) if not valid.all() else stored.size]
        if not (
            isinstance(record, dict)
            and all(
                isinstance(record.get(k), int) and record[k] >= 0 for k in ("episodes", "steps")
            )
        ):
            raise D2BCError(
                f"{self.path / 'zarr.json'}: committed = {record!r} is invalid: expected "
                '{"episodes": E, "steps": S}, two whole numbers >= 0 (the commit record)'
            )
        episodes, steps = record["episodes"], record["steps"]
        ends = stored[:episodes]
        if ends.size != episodes or (episodes and int(ends[-1]) != steps):
            raise D2BCError(
                f"{self.path}: meta/episode_ends holds {stored.size} entries ending at "
                f"{int(stored[-1]) if stored.size else 0}, but the commit record says "
                f"{episodes} episodes and {steps} steps: the store is damaged"
            )
        return ends

    def _validate(self) -> None:
        ends = self._ends = self._committed_ends()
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
            missing = self._missing_chunks(name, committed) if self._every_chunk_written else []
            if missing:
                raise D2BCError(
                    f"{self.path}: {name} is missing chunk file(s) {missing[:5]} of the "
                    f"{committed} committed steps (zarr would read them as zeros): the store is "
                    "damaged; collect it again"
                )

    @property
    def _every_chunk_written(self) -> bool:
        """Stores of d2bc 0.1 let zarr skip all-zero chunks: a missing file proves nothing."""
        return bool(self.group.attrs.get("every_chunk_written", False))

    def _missing_chunks(self, name: str, steps: int) -> list[str]:
        """Chunk files of the first `steps` rows that are not on disk (zarr reads them as the
        fill value, so a lost file would silently become zeros)."""
        arr = self._array(name)
        rows = arr.chunks[0]
        rest = (0,) * (arr.ndim - 1)
        keys = [arr.metadata.encode_chunk_key((i, *rest)) for i in range(math.ceil(steps / rows))]
        return [k for k in keys if not (self.path / name / k).is_file()]

    def check(self) -> dict[str, int]:
        """Read and decode every committed chunk of every array (slow; `d2bc info --check`).
        Returns the chunks read per array; raises naming the first array that fails."""
        read: dict[str, int] = {}
        for name in ["meta/episode_ends", *(f"data/{n}" for n in self._data_names())]:
            arr = self._array(name)
            steps = self._ends.size if name.startswith("meta/") else self.num_steps
            rows = arr.chunks[0]
            for start in range(0, steps, rows):
                try:
                    values = arr[start : min(start + rows, steps)]
                except Exception as exc:
                    raise D2BCError(
                        f"{self.path}: {name} rows {start}..{min(start + rows, steps) - 1} "
                        f"cannot be decoded ({exc}): the store is damaged"
                    ) from exc
                if values.dtype.kind == "f" and not np.isfinite(values).all():
                    raise D2BCError(
                        f"{self.path}: {name} rows {start}..{start + len(values) - 1} hold "
                        "non-finite values"
                    )
                outside = self._outside_bounds(values, start) if name == "data/action" else None
                if outside:
                    raise D2BCError(f"{self.path}: {outside}: the store is damaged")
            read[name] = math.ceil(steps / rows)
        return read

    def _data_names(self) -> list[str]:
        return ["obs", "action", *self.spec.extras]

    # ----------------------------------------------------------------- reading
    @property
    def metadata(self) -> dict[str, Any]:
        return dict(self.group.attrs.get("metadata", {}))

    def require_metadata(self, expected: Mapping[str, Any]) -> None:
        """Refuse to extend a store collected with other settings (seed, preset, ...)."""
        have = self.metadata
        differ = [k for k, v in expected.items() if k in have and have[k] != v]
        if differ:
            raise D2BCError(
                f"{self.path}: was collected with "
                + ", ".join(f"{k}={have[k]!r}" for k in differ)
                + ", not "
                + ", ".join(f"{k}={expected[k]!r}" for k in differ)
                + "; use another --out (or delete the store to collect it again)"
            )

    def update_metadata(self, values: Mapping[str, Any]) -> None:
        """Merge `values` into the store's metadata (e.g. a collection's progress record)."""
        self.group.attrs["metadata"] = {**self.metadata, **dict(values)}

    @property
    def episode_ends(self) -> np.ndarray:
        return self._ends.copy()

    @property
    def num_episodes(self) -> int:
        return int(self._ends.size)

    @property
    def num_steps(self) -> int:
        ends = self.episode_ends
        return int(ends[-1]) if ends.size else 0

    def read(self, name: str) -> np.ndarray:
        """All committed steps of `data/<name>` (obs, action or an extra) as one array;
        actions are checked against the spec (finite, within bounds) as they are read."""
        try:
            values = self._array(f"data/{name}")[: self.num_steps]
        except Exception as exc:  # zarr/blosc: a truncated or overwritten chunk file
            raise D2BCError(
                f"{self.path}: data/{name} cannot be decoded ({exc}): the store is damaged "
                f"(`d2bc info --check {self.path}` names the rows)"
            ) from exc
        if name == "action":
            bad = ~np.isfinite(values)
            outside = (
                f"action step {int(np.argwhere(bad)[0][0])} is not finite"
                if bad.any()
                else self._outside_bounds(values)
            )
            if outside:
                raise D2BCError(f"{self.path}: {outside}: the store is damaged")
        return values

    def episode(self, index: int) -> dict[str, np.ndarray]:
        ends = self.episode_ends
        if not -len(ends) <= index < len(ends):
            raise D2BCError(f"{self.path}: episode {index} out of range (0..{len(ends) - 1})")
        index %= len(ends)
        start = int(ends[index - 1]) if index > 0 else 0
        stop = int(ends[index])
        return {n: self._array(f"data/{n}")[start:stop] for n in self._data_names()}

    def size_on_disk(self) -> int:
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())

    def fingerprint(self) -> str:
        """What identifies this data without reading its frames: the spec, the committed
        episode ends and a digest of every action (a store collected anew, extended or swapped
        for another at the same path gets another fingerprint)."""
        actions = hashlib.sha256(np.ascontiguousarray(self.read("action")).tobytes()).hexdigest()
        return sha256_json({"spec": asdict(self.spec), "ends": self.episode_ends.tolist(),
                            "actions": actions})  # fmt: skip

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

        Steps are written first, then their ends; the commit record commits them. Validates
        shapes, dtypes and values (finite, actions within the declared bounds) before anything
        is written.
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
        self._check_values(action, extras)
        committed = self.num_steps
        for name, values in {"obs": obs, "action": action, **extras}.items():
            _append_after(self._array(f"data/{name}"), committed, values)
        ends = committed + np.cumsum(lengths, dtype=np.int64)
        _append_after(self._array("meta/episode_ends"), self.num_episodes, ends)
        all_ends = np.concatenate([self._ends, ends])
        self.group.attrs["committed"] = {"episodes": len(all_ends), "steps": int(all_ends[-1])}
        self._ends = all_ends

    def _check_values(self, action: np.ndarray, extras: Mapping[str, np.ndarray]) -> None:
        for name, values in {"action": action, **extras}.items():
            if not np.isfinite(values).all():
                row = int(np.argwhere(~np.isfinite(values))[0][0])
                raise D2BCError(
                    f"{self.path}: {name} step {row} is {values[row].tolist()}: expected finite "
                    "values (nothing was written)"
                )
        outside = self._outside_bounds(action)
        if outside:
            raise D2BCError(f"{self.path}: {outside} (nothing was written)")

    def _outside_bounds(self, action: np.ndarray, first_step: int = 0) -> str | None:
        """The first action outside the spec's bounds, described; None when all are within."""
        low = np.asarray(self.spec.action_low, np.float32)
        high = np.asarray(self.spec.action_high, np.float32)
        slack = 1e-5 * np.maximum(high - low, 1.0)
        outside = (action < low - slack) | (action > high + slack)
        if not outside.any():
            return None
        row, col = (int(v) for v in np.argwhere(outside)[0])
        return (
            f"action {self.spec.action_names[col]!r} at step {first_step + row} is "
            f"{float(action[row, col]):g}: expected within the declared bounds "
            f"[{low[col]:g}, {high[col]:g}]"
        )


def _append_after(arr: zarr.Array, committed: int, values: np.ndarray) -> None:
    """Append `values` after the first `committed` rows, dropping any uncommitted tail."""
    if arr.shape[0] != committed:
        arr.resize((committed, *arr.shape[1:]))
    arr.append(values, axis=0)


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

    def keep_first(self, steps: int) -> None:
        """Drop all but the first `steps` buffered steps (none where `steps` <= 0)."""
        self._steps = {k: v[: max(steps, 0)] for k, v in self._steps.items()}
