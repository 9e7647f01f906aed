"""Writing Claw demonstrations into an episode store, and the held-out evaluation scenes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from d2bc.data.store import EpisodeStore, StoreSpec
from d2bc.envs.claw.generator import MASK_SIZE, OBS_SIZE, SHAPES, ClawGenerator, ClawScene
from d2bc.errors import D2BCError
from d2bc.progress import tqdm

ENV_ID = "d2bc/Claw-v1"
CHUNK = 500  # scenes per committed write; a crash loses at most the chunk in progress
EVAL_OBJECT_COUNTS = (1, 1, 2, 2, 3, 3, 3)


def claw_spec() -> StoreSpec:
    return StoreSpec(
        env_id=ENV_ID,
        obs_shape=(OBS_SIZE, OBS_SIZE, 3),
        action_names=("x", "y"),
        action_low=(0.0, 0.0),
        action_high=(1.0, 1.0),
        extras={"num_objects": ()},
    )


def collect_claw(
    path: str | Path,
    num_pairs: int,
    seed: int,
    progress: bool = True,
    objects: tuple[int, int] = (1, 3),
) -> EpisodeStore:
    """Write `num_pairs` (image, valid point) pairs, one episode each; resumes a partial store.

    Chunk i is drawn from its own seed (seed, i), so a resumed collection yields the same data
    as an uninterrupted one.
    """
    path = Path(path)
    if path.exists():
        store = EpisodeStore.open(path, mode="a")
        if store.spec.env_id != ENV_ID:
            raise D2BCError(f"{path}: holds {store.spec.env_id!r} episodes, not {ENV_ID!r}")
        store.require_metadata({"seed": seed, "objects_per_scene": list(objects)})
    else:
        store = EpisodeStore.create(
            path,
            claw_spec(),
            {
                "seed": seed,
                "expert": "uniform valid point per image",
                "mask_size": MASK_SIZE,
                "objects_per_scene": list(objects),
                "shapes": list(SHAPES),
                "action_units": "image fraction; metrics in mask pixels (1/64 image width)",
            },
        )
    done = store.num_episodes
    bar = tqdm(total=num_pairs, initial=done, desc="claw pairs", disable=not progress, unit="pair")
    for chunk in range(done // CHUNK, -(-num_pairs // CHUNK)):
        start = chunk * CHUNK
        if start < done:  # a partial chunk can only come from a different num_pairs
            continue
        n = min(CHUNK, num_pairs - start)
        gen = ClawGenerator(np.random.SeedSequence([seed, chunk]).generate_state(1)[0], *objects)
        scenes = [gen.scene() for _ in range(n)]
        actions = np.stack([gen.valid_action(s) for s in scenes])
        store.append_episodes(
            [1] * n,
            np.stack([s.image for s in scenes]),
            actions,
            {"num_objects": np.array([s.num_objects for s in scenes])},
        )
        bar.update(n)
    bar.close()
    return store


def eval_scenes(seed: int) -> list[ClawScene]:
    """The 7 held-out observations (1, 2 and 3 objects), from a stream training never uses."""
    gen = ClawGenerator(np.random.SeedSequence([seed, 2**31 - 1]).generate_state(1)[0])
    return [gen.scene(n) for n in EVAL_OBJECT_COUNTS]


def save_scenes(path: Path, scenes: list[ClawScene]) -> None:
    np.savez_compressed(
        path,
        images=np.stack([s.image for s in scenes]),
        masks=np.stack([s.mask for s in scenes]),
        labels=np.stack([s.labels for s in scenes]),
        shapes=np.array([",".join(s.shapes) for s in scenes]),
    )


def load_scenes(path: Path) -> list[ClawScene]:
    """The evaluation scenes `save_scenes` wrote, or an error naming the file."""
    expected = ("images", "masks", "labels", "shapes")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in expected}
    except (OSError, ValueError, KeyError, EOFError) as exc:
        raise D2BCError(
            f"{path}: not an evaluation-scene file ({exc}); expected a .npz with arrays "
            f"{', '.join(expected)} (d2bc collect claw writes it)"
        ) from exc
    if len({len(v) for v in arrays.values()}) != 1 or arrays["images"].ndim != 4:
        raise D2BCError(f"{path}: arrays {expected} must hold one entry per scene")
    return [
        ClawScene(img, mask, labels, tuple(str(shapes).split(",")))
        for img, mask, labels, shapes in zip(*arrays.values(), strict=True)
    ]
