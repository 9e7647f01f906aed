"""Demonstrations in other libraries' formats, in and out of the episode store.

    d2bc import diffusion-policy replay.zarr --out store.zarr    (zarr v2 or v3)
    d2bc import robomimic demos.hdf5 --obs-key agentview_image --out store.zarr
    d2bc import minari DATASET_ID_OR_FOLDER --out store.zarr
    d2bc export diffusion-policy store.zarr --out replay.zarr    (zarr v2: what it reads)
    d2bc export minari store.zarr --out DATASETS_ROOT --dataset-id me/task-v0

The layouts, as each library writes them:

    diffusion_policy ReplayBuffer (diffusion_policy/common/replay_buffer.py)
      data/<key>          (N, ...) per-step arrays: an image key (N, H, W, C), `action` (N, D)
      meta/episode_ends   (E,) int64 cumulative step counts
    robomimic HDF5 (robomimic docs, "Dataset Structure")
      data/demo_K/obs/<key>   (T, H, W, C) uint8 image observations (and low-dim ones)
      data/demo_K/actions     (T, D) float
      data.attrs["env_args"]  JSON with env_name
    Minari (minari.MinariDataset)
      episode.observations    (T + 1, ...): the observation after the last action too
      episode.actions         (T, D) for a Box action space

An imported store holds what a policy needs: frames (uint8; float images in [0, 255] are
rounded, in [0, 1] scaled by 255) and actions (float32), with the action bounds of the
source's action space where it declares finite ones, else the data's per-dimension min and
max. `metadata.imported_from` names the source. Export writes the same frames and actions
back, so import -> export -> import is byte-identical in observations and actions. Each source
is checked before anything is written: a missing key or a wrong shape is one line naming the
file and what is missing.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from d2bc.data.store import EpisodeStore, StoreSpec
from d2bc.errors import D2BCError

FORMATS_IN = ("diffusion-policy", "robomimic", "minari")
FORMATS_OUT = ("diffusion-policy", "minari")
IMAGE_KEYS = ("img", "image", "rgb", "camera0_rgb", "agentview_image")
BATCH_STEPS = 20_000  # steps appended per commit while importing


@dataclass
class Source:
    """What an importer found, checked before any store is written."""

    env_id: str
    frame_shape: tuple[int, ...]  # (H, W) or (H, W, C)
    action_dim: int
    bounds: tuple[np.ndarray, np.ndarray] | None  # the source's declared finite bounds
    episodes: Iterator[tuple]  # (frames, actions, extras: {name: (T, ...)}) per episode
    described: dict  # metadata.imported_from
    extras: dict[str, tuple[int, ...]] = field(default_factory=dict)  # carried per step


@dataclass
class RawFrames:
    """One episode's images as the source holds them; `uint8_frames` converts a whole
    dataset at once, so that one scale holds for all of its episodes."""

    values: np.ndarray
    where: str  # the file and episode, for errors


def raw_frames(values, where: str) -> RawFrames:
    values = np.asarray(values)
    if not (values.dtype == np.uint8 or np.issubdtype(values.dtype, np.floating)
            or np.issubdtype(values.dtype, np.integer)):  # fmt: skip
        raise D2BCError(f"{where}: images of dtype {values.dtype}; expected uint8 or float")
    return RawFrames(values, where)


def uint8_frames(
    episodes: list[tuple[RawFrames, np.ndarray]],
) -> list[tuple[np.ndarray, np.ndarray]]:
    """uint8 frames for every episode: uint8 as they are; other numbers in [0, 255] rounded,
    or scaled from [0, 1] when the whole dataset lies in [0, 1]. The scale is decided once
    for the dataset (per episode, a dark episode of 0-255 floats whose pixels are 0 or 1 was
    scaled to 0/255 while the others were not); a dataset mixing uint8 with other images,
    or episodes in [0, 1] (fractional values) with others in [0, 255], is refused."""
    other = [r for r, *_ in episodes if r.values.dtype != np.uint8]
    if not other:
        return [(r.values, *rest) for r, *rest in episodes]
    if len(other) != len(episodes):
        first = next(r for r, *_ in episodes if r.values.dtype == np.uint8)
        raise D2BCError(f"{other[0].where}: {other[0].values.dtype} images, but {first.where} "
                        "holds uint8 ones; expected one image type for the whole dataset")  # fmt: skip
    sized = [r for r in other if r.values.size]
    lo = min((float(r.values.min()) for r in sized), default=0.0)
    hi = max((float(r.values.max()) for r in sized), default=0.0)
    if lo < 0 or hi > 255:
        where = next(r.where for r in sized if r.values.min() < 0 or r.values.max() > 255)
        raise D2BCError(f"{where}: image values in [{lo:g}, {hi:g}]; expected [0, 1] or [0, 255]")
    unit = hi <= 1.0
    if not unit:
        for r in sized:
            v = r.values
            if v.max() <= 1.0 and np.any((v > 0) & (v < 1)):
                raise D2BCError(f"{r.where}: images in [0, 1] while others reach {hi:g}; "
                                "expected one scale, [0, 1] or [0, 255], for the whole dataset")  # fmt: skip
    scale = 255.0 if unit else 1.0
    return [(np.clip(np.rint(r.values.astype(np.float64) * scale), 0, 255).astype(np.uint8), *rest)
            for r, *rest in episodes]  # fmt: skip


def _check_frames(shape: tuple[int, ...], where: str) -> None:
    if len(shape) not in (3, 4) or (len(shape) == 4 and shape[-1] not in (1, 3, 4)):
        raise D2BCError(f"{where}: shape {shape}; expected image frames (N, H, W) or "
                        "(N, H, W, C) with C of 1, 3 or 4, channels last")  # fmt: skip


def _actions(values, where: str, steps: int) -> np.ndarray:
    action = np.asarray(values, np.float32)
    if action.ndim == 1:
        action = action[:, None]
    if action.ndim != 2 or len(action) != steps:
        raise D2BCError(f"{where}: actions of shape {np.shape(values)}; expected ({steps}, D)")
    return action


# ------------------------------------------------------------------ diffusion_policy (zarr)
def read_diffusion_policy(path: Path, obs_key: str | None, action_key: str) -> Source:
    import zarr

    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as exc:
        raise D2BCError(f"{path}: not a zarr group ({exc})") from exc
    keys = set(root["data"].array_keys()) if "data" in root else set()
    if "meta" not in root or "episode_ends" not in root["meta"]:
        raise D2BCError(f"{path}: no meta/episode_ends; expected a diffusion_policy replay "
                        "buffer (data/<key>, meta/episode_ends)")  # fmt: skip
    if action_key not in keys:
        raise D2BCError(f"{path}: no data/{action_key}; arrays: {sorted(keys)} (--action-key)")
    obs_key = obs_key or _image_key(path, {k: root["data"][k].shape for k in keys})
    if obs_key not in keys:
        raise D2BCError(f"{path}: no data/{obs_key}; arrays: {sorted(keys)} (--obs-key)")
    images, actions = root["data"][obs_key], root["data"][action_key]
    _check_frames(tuple(images.shape), f"{path}/data/{obs_key}")
    ends = np.asarray(root["meta"]["episode_ends"][:], np.int64)
    if ends.size == 0 or np.any(np.diff(ends) <= 0) or ends[0] <= 0 or ends[-1] > images.shape[0]:
        raise D2BCError(f"{path}: meta/episode_ends {ends[:5].tolist()}...: expected increasing "
                        f"positive step counts up to the {images.shape[0]} steps of data/{obs_key}")  # fmt: skip
    if actions.shape[0] < ends[-1]:
        raise D2BCError(f"{path}: data/{action_key} has {actions.shape[0]} steps; episode_ends "
                        f"names {int(ends[-1])}")  # fmt: skip

    # the other per-step arrays (state, keypoints, ...): carried as extras; further image
    # arrays (a second camera) are not (one image key a store)
    others = {k: root["data"][k] for k in sorted(keys - {obs_key, action_key})
              if root["data"][k].shape[:1] == (images.shape[0],) and len(root["data"][k].shape) <= 2}  # fmt: skip

    def episodes():
        for k, (start, end) in enumerate(zip(np.concatenate([[0], ends[:-1]]), ends, strict=True)):
            where = f"{path}/data/{obs_key} episode {k}"
            yield (raw_frames(images[start:end], where),
                   _actions(actions[start:end], f"{path}/data/{action_key}", end - start),
                   {name: np.asarray(a[start:end], np.float32) for name, a in others.items()})  # fmt: skip

    attrs = dict(root.attrs)
    return Source(
        str(attrs.get("env_id", f"diffusion_policy:{path.stem}")), tuple(images.shape[1:]),
        int(np.prod(actions.shape[1:])) if len(actions.shape) > 1 else 1, None, episodes(),
        {"format": "diffusion-policy", "source": str(path), "obs_key": obs_key,
         "action_key": action_key, "zarr_format": _zarr_format(root)},
        {name: tuple(a.shape[1:]) for name, a in others.items()},
    )  # fmt: skip


def _zarr_format(root) -> int:
    return int(getattr(root.metadata, "zarr_format", 3))


def _image_key(path: Path, shapes: dict[str, tuple]) -> str:
    """The image array among a source's: a known name, else the one array shaped like frames."""
    for key in IMAGE_KEYS:
        if key in shapes:
            return key
    frames = [k for k, s in shapes.items() if len(s) == 4 and s[-1] in (1, 3, 4)]
    if len(frames) == 1:
        return frames[0]
    raise D2BCError(f"{path}: which array holds the images? candidates {sorted(frames)} of "
                    f"{sorted(shapes)}; give --obs-key")  # fmt: skip


# ----------------------------------------------------------------------- robomimic (HDF5)
ROBOMIMIC_EXTRAS = {"rewards": "reward", "dones": "done"}  # its per-step arrays -> extras


def read_robomimic(path: Path, obs_key: str | None, action_key: str) -> Source:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:  # h5py's message spans lines: one line, as every error here
        what = "a folder" if path.is_dir() else " ".join(str(exc).split())
        raise D2BCError(f"{path}: not an HDF5 file ({what}); robomimic datasets are .hdf5 "
                        "files") from None  # fmt: skip
    if "data" not in f or not any(k.startswith("demo") for k in f["data"]):
        f.close()
        raise D2BCError(f"{path}: no data/demo_* groups; expected robomimic's layout "
                        "(data/demo_K/obs/<key>, data/demo_K/actions)")  # fmt: skip
    demos = sorted((k for k in f["data"] if k.startswith("demo")),
                   key=lambda k: int(k.split("_")[-1]) if k.split("_")[-1].isdigit() else k)  # fmt: skip
    first = f["data"][demos[0]]
    if "obs" not in first:
        f.close()
        raise D2BCError(f"{path}: data/{demos[0]} has no obs group")
    shapes = {k: first["obs"][k].shape for k in first["obs"]}
    obs_key = obs_key or _image_key(path, shapes)
    for demo in demos:
        group = f["data"][demo]
        for what in (f"obs/{obs_key}", action_key):
            if what not in group:
                f.close()
                raise D2BCError(f"{path}: data/{demo}/{what} is missing (obs keys of "
                                f"{demos[0]}: {sorted(shapes)}; --obs-key, --action-key)")  # fmt: skip
    _check_frames(tuple(first["obs"][obs_key].shape), f"{path}/data/{demos[0]}/obs/{obs_key}")
    env_id = "robomimic"
    if "env_args" in f["data"].attrs:
        with contextlib.suppress(ValueError, KeyError, TypeError):
            env_id = f"robomimic:{json.loads(f['data'].attrs['env_args'])['env_name']}"
    action_shape = first[action_key].shape
    carried = {key: all(key in f["data"][d] for d in demos) for key in ROBOMIMIC_EXTRAS}

    def episodes():
        try:
            for demo in demos:
                group = f["data"][demo]
                try:
                    images, actions = group["obs"][obs_key][:], group[action_key][:]
                except (KeyError, OSError, RuntimeError) as exc:  # a damaged object header
                    raise D2BCError(f"{path}/data/{demo}: unreadable ({' '.join(str(exc).split())}"
                                    "); the file is damaged") from None  # fmt: skip
                frames = raw_frames(images, f"{path}/data/{demo}/obs/{obs_key}")
                extras = {name: np.asarray(group[key][:], np.float32).reshape(len(images))
                          for key, name in ROBOMIMIC_EXTRAS.items() if carried[key]}  # fmt: skip
                yield frames, _actions(actions, f"{path}/data/{demo}/{action_key}",
                                       len(frames.values)), extras  # fmt: skip
        finally:
            f.close()

    return Source(env_id, tuple(first["obs"][obs_key].shape[1:]),
                  int(action_shape[1]) if len(action_shape) > 1 else 1, None, episodes(),
                  {"format": "robomimic", "source": str(path), "obs_key": obs_key,
                   "action_key": action_key, "demos": len(demos)},
                  {name: () for key, name in ROBOMIMIC_EXTRAS.items() if carried[key]})  # fmt: skip


# ------------------------------------------------------------------------------- Minari
def _minari_dataset(source: str):
    try:
        import minari
    except ImportError as exc:
        raise D2BCError("the minari format needs the minari package: pip install "
                        "'d2bc[minari]'") from exc  # fmt: skip
    path = Path(source)
    if (path / "data" / "metadata.json").is_file():
        path = path / "data"
    if (path / "metadata.json").is_file():
        return minari.MinariDataset(path), str(path)
    try:
        return minari.load_dataset(source), source
    except Exception as exc:  # minari raises several types for an unknown id
        raise D2BCError(f"{source}: neither a Minari dataset folder (with data/metadata.json) "
                        f"nor a local dataset id ({exc})") from exc  # fmt: skip


MINARI_EXTRAS = {"rewards": "reward", "terminations": "terminated", "truncations": "truncated"}


def read_minari(source: str, obs_key: str | None, action_key: str) -> Source:
    import gymnasium as gym

    dataset, where = _minari_dataset(source)
    space, actions = dataset.observation_space, dataset.action_space
    if isinstance(space, gym.spaces.Dict):
        if obs_key is None or obs_key not in space.spaces:
            raise D2BCError(f"{where}: observations are a Dict of {sorted(space.spaces)}; "
                            "give --obs-key for the image")  # fmt: skip
        frame_space = space.spaces[obs_key]
    elif obs_key is not None:
        raise D2BCError(f"{where}: observations are one {type(space).__name__}; --obs-key "
                        f"{obs_key!r} names none")  # fmt: skip
    else:
        frame_space = space
    if not isinstance(frame_space, gym.spaces.Box):
        raise D2BCError(f"{where}: the observations are {frame_space}; expected image frames")
    _check_frames((0, *frame_space.shape), where)
    if not isinstance(actions, gym.spaces.Box):
        raise D2BCError(f"{where}: action space {actions}; d2bc's policies take continuous "
                        "(Box) actions")  # fmt: skip
    low, high = actions.low.reshape(-1), actions.high.reshape(-1)
    bounds = (low, high) if np.all(np.isfinite(low)) and np.all(np.isfinite(high)) else None
    env_id = dataset.spec.env_spec.id if dataset.spec.env_spec is not None else f"minari:{where}"

    def episodes():
        for episode in dataset.iterate_episodes():
            obs = episode.observations[obs_key] if obs_key else episode.observations
            steps = len(episode.actions)
            frames = raw_frames(np.asarray(obs)[:steps], f"{where} episode {episode.id}")
            extras = {name: np.asarray(getattr(episode, field), np.float32).reshape(steps)
                      for field, name in MINARI_EXTRAS.items()}  # fmt: skip
            yield frames, _actions(np.asarray(episode.actions).reshape(steps, -1),
                                   f"{where} episode {episode.id}", steps), extras  # fmt: skip

    described = {"format": "minari", "source": where, "obs_key": obs_key,
                 "dataset_id": dataset.spec.dataset_id}  # fmt: skip
    if dataset.spec.env_spec is not None:  # written back by an export
        described["env_spec"] = dataset.spec.env_spec.to_json()
    return Source(env_id, tuple(frame_space.shape), int(np.prod(actions.shape)), bounds,
                  episodes(), described, {name: () for name in MINARI_EXTRAS.values()})  # fmt: skip


READERS = {"diffusion-policy": read_diffusion_policy, "robomimic": read_robomimic,
           "minari": read_minari}  # fmt: skip


def import_store(
    fmt: str,
    source: str,
    out: Path,
    obs_key: str | None = None,
    action_key: str = "action",
    env_id: str | None = None,
    control_hz: float | None = None,
) -> EpisodeStore:
    """Read `source` in `fmt` into a new episode store at `out` (refused if it exists)."""
    if fmt not in READERS:
        raise D2BCError(f"import format {fmt!r}: expected one of {', '.join(FORMATS_IN)}")
    if out.exists():
        raise D2BCError(f"--out {out}: already exists; importing writes a new store")
    if fmt != "minari" and not Path(source).exists():
        raise D2BCError(f"{source}: no such file or folder")
    if fmt == "robomimic" and action_key == "action":
        action_key = "actions"  # robomimic's name
    found = READERS[fmt](Path(source) if fmt != "minari" else source, obs_key, action_key)
    raw = list(found.episodes)  # checked whole before the store exists
    empty = [r.where for r, a, _ in raw if len(a) == 0]
    if empty:
        raise D2BCError(f"{empty[0]}: an episode with no steps; expected at least one")
    episodes = uint8_frames(raw)
    if not episodes:
        raise D2BCError(f"{source}: no episodes")
    for frames, actions, extras in episodes:
        shapes = {k: tuple(v.shape[1:]) for k, v in extras.items()}
        if shapes != found.extras or any(len(v) != len(actions) for v in extras.values()):
            raise D2BCError(f"{source}: an episode with per-step arrays {shapes}, unlike the "
                            f"dataset's {found.extras}")  # fmt: skip
        if tuple(frames.shape[1:]) != found.frame_shape or actions.shape[1] != found.action_dim:
            raise D2BCError(f"{source}: an episode of frames {frames.shape[1:]} and actions "
                            f"{actions.shape[1]}, unlike the first's {found.frame_shape} and "
                            f"{found.action_dim}")  # fmt: skip
        if not np.isfinite(actions).all():
            raise D2BCError(f"{source}: non-finite actions; expected finite values")
    all_actions = np.concatenate([a for _, a, _ in episodes])
    if found.bounds is not None:
        low, high = (np.asarray(b, np.float64) for b in found.bounds)
    else:
        low, high = all_actions.min(0).astype(np.float64), all_actions.max(0).astype(np.float64)
        flat = high <= low
        low, high = np.where(flat, low - 1.0, low), np.where(flat, high + 1.0, high)
    frame_shape = found.frame_shape
    if len(frame_shape) == 3 and frame_shape[-1] == 1:
        frame_shape = frame_shape[:2]
    spec = StoreSpec(
        env_id=env_id or found.env_id,
        obs_shape=tuple(int(v) for v in frame_shape),
        action_names=tuple(f"a{i}" for i in range(found.action_dim)),
        action_low=tuple(float(v) for v in low),
        action_high=tuple(float(v) for v in high),
        control_hz=control_hz,
        extras=dict(found.extras),
    )
    store = EpisodeStore.create(out, spec, {"imported_from": found.described})
    batch: list[tuple] = []
    for item in [*episodes, None]:
        if item is not None:
            batch.append(item)
        if batch and (item is None or sum(len(a) for _, a, _ in batch) >= BATCH_STEPS):
            frames = np.concatenate([f.reshape(len(f), *frame_shape) for f, _, _ in batch])
            extras = {k: np.concatenate([e[k] for _, _, e in batch]) for k in found.extras}
            store.append_episodes([len(a) for _, a, _ in batch], frames,
                                  np.concatenate([a for _, a, _ in batch]), extras)  # fmt: skip
            batch = []
    return store


# ------------------------------------------------------------------------------- export
def _store_episodes(store: EpisodeStore) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    obs, action = store.read("obs"), store.read("action")
    starts = np.concatenate([[0], store.episode_ends[:-1]])
    for start, end in zip(starts, store.episode_ends, strict=True):
        yield obs[start:end], action[start:end]


def export_diffusion_policy(store: EpisodeStore, out: Path, zarr_format: int = 2) -> Path:
    """A diffusion_policy replay buffer: data/img (N, H, W, C) uint8, data/action (N, D)
    float32, meta/episode_ends; zarr v2 by default (diffusion_policy pins zarr 2)."""
    import zarr

    if out.exists():
        raise D2BCError(f"--out {out}: already exists; export writes a new replay buffer")
    obs, action = store.read("obs"), store.read("action")
    if obs.ndim == 3:
        obs = obs[..., None]
    root = zarr.open_group(str(out), mode="w", zarr_format=zarr_format)
    chunk = max(1, (4 * 2**20) // int(np.prod(obs.shape[1:])))
    root.create_array("data/img", data=obs, chunks=(chunk, *obs.shape[1:]))
    root.create_array("data/action", data=action, chunks=(max(1, min(len(action), 65536)),
                                                          action.shape[1]))  # fmt: skip
    root.create_array("meta/episode_ends", data=store.episode_ends.astype(np.int64))
    for name in store.spec.extras:  # per-step arrays the store holds (state, reward, ...)
        values = store.read(name)
        root.create_array(f"data/{name}", data=values,
                          chunks=(max(1, min(len(values), 65536)), *values.shape[1:]))  # fmt: skip
    root.attrs["env_id"] = store.spec.env_id
    return out


def export_cannot_carry(store: EpisodeStore, fmt: str) -> list[str]:
    """What an export to `fmt` leaves behind of what the store holds (printed in one line)."""
    lost = []
    if fmt == "minari":
        lost.append("the observation after each episode's last action (a store holds none: "
                    "the last frame is repeated)")  # fmt: skip
        other = sorted(set(store.spec.extras) - set(MINARI_EXTRAS.values()))
        if other:
            lost.append(f"the per-step arrays {other} (Minari's episodes hold rewards, "
                        "terminations and truncations)")  # fmt: skip
    meta = sorted(set(store.metadata) - {"created", "imported_from"})
    if meta:
        lost.append(f"the store's metadata {meta}")
    return lost


def export_minari(store: EpisodeStore, out: Path, dataset_id: str) -> Path:
    """A Minari dataset `dataset_id` under the datasets root `out` (MINARI_DATASETS_PATH),
    with the store's rewards, terminations and truncations where it holds them (imported
    from Minari or robomimic) and the environment spec an import recorded. Minari holds
    T + 1 observations per episode: the last frame is repeated as the one after the last
    action (an import drops it again)."""
    import gymnasium as gym

    try:
        import minari
        from minari.data_collector import EpisodeBuffer
        from minari.dataset.minari_dataset import parse_dataset_id
    except ImportError as exc:
        raise D2BCError("the minari format needs the minari package: pip install "
                        "'d2bc[minari]'") from exc  # fmt: skip
    try:  # Minari's own rule for an id, before anything is written
        parse_dataset_id(dataset_id)
    except ValueError as exc:
        raise D2BCError(f"--dataset-id {dataset_id!r}: {str(exc).splitlines()[0]}") from None
    # Minari joins MINARI_DATASETS_PATH with the dataset's own paths: relative, it doubled
    out = Path(out).resolve()
    target = out / dataset_id
    if target.exists():
        raise D2BCError(f"{target}: already exists; export writes a new dataset")
    spec = store.spec
    frame_shape = tuple(spec.obs_shape)
    observation_space = gym.spaces.Box(0, 255, frame_shape, np.uint8)
    action_space = gym.spaces.Box(np.asarray(spec.action_low, np.float32),
                                  np.asarray(spec.action_high, np.float32), dtype=np.float32)  # fmt: skip
    held = {name: store.read(name) for name in MINARI_EXTRAS.values() if name in spec.extras}
    starts = np.concatenate([[0], store.episode_ends[:-1]])
    buffers = []
    for i, (frames, actions) in enumerate(_store_episodes(store)):
        steps, lo = len(actions), int(starts[i])
        terminal = (
            held["terminated"][lo : lo + steps] > 0.5
            if "terminated" in held
            else np.zeros(steps, bool)
        )
        if "truncated" in held:
            truncated = held["truncated"][lo : lo + steps] > 0.5
        else:  # the store does not say how its episodes ended: each ends truncated
            truncated = np.zeros(steps, bool)
            truncated[-1] = not terminal[-1]
        rewards = (
            held["reward"][lo : lo + steps] if "reward" in held else np.zeros(steps, np.float32)
        )
        buffers.append(EpisodeBuffer(
            id=i, observations=np.concatenate([frames, frames[-1:]]), actions=actions,
            rewards=rewards.astype(np.float32), terminations=terminal, truncations=truncated,
            infos={},
        ))  # fmt: skip
    env_spec = (store.metadata.get("imported_from") or {}).get("env_spec")
    env = gym.envs.registration.EnvSpec.from_json(env_spec) if env_spec else None
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(out)
    made = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
        minari.create_dataset_from_buffers(
            dataset_id, buffers, env=env, observation_space=observation_space,
            action_space=action_space,
            algorithm_name="d2bc export", description=f"exported by d2bc from {store.path}",
            author="d2bc", author_email="-", code_permalink="-", jpeg_encoding=False,
        )  # fmt: skip
    except BaseException:  # no half-written dataset blocks the retry
        shutil.rmtree(target, ignore_errors=True)
        if made:
            shutil.rmtree(out, ignore_errors=True)
        raise
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
    return target
