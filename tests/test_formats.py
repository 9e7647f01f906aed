"""Demonstrations in and out: each format read from a real file its own library wrote
(zarr's v2 and v3 formats as diffusion_policy lays them out, h5py in robomimic's layout,
Minari's DataCollector on a gymnasium env), the round trip byte-identical, bad files refused
in one line, and `d2bc train` on an imported store with the imported presets."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from d2bc.cli import main
from d2bc.data.formats import import_store
from d2bc.data.store import EpisodeStore
from d2bc.errors import D2BCError

RNG = np.random.default_rng(0)
LENGTHS = (7, 5, 9)
FRAMES = RNG.integers(0, 256, (sum(LENGTHS), 24, 24, 3), dtype=np.uint8)
ACTIONS = RNG.uniform(-1, 1, (sum(LENGTHS), 2)).astype(np.float32)


def _diffusion_policy_buffer(path, zarr_format: int, float_images: bool = False) -> None:
    """A replay buffer as diffusion_policy's ReplayBuffer writes it (data/*, meta/episode_ends)."""
    import zarr

    root = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    images = FRAMES.astype(np.float32) if float_images else FRAMES  # pusht keeps float 0-255
    root.create_array("data/img", data=images, chunks=(8, 24, 24, 3))
    root.create_array("data/action", data=ACTIONS, chunks=(8, 2))
    root.create_array("data/state", data=RNG.normal(size=(len(ACTIONS), 5)), chunks=(8, 5))
    root.create_array("meta/episode_ends", data=np.cumsum(LENGTHS).astype(np.int64))


def _check_store(store: EpisodeStore) -> None:
    assert store.num_episodes == 3 and store.episode_ends.tolist() == np.cumsum(LENGTHS).tolist()
    np.testing.assert_array_equal(store.read("obs"), FRAMES)
    np.testing.assert_array_equal(store.read("action"), ACTIONS)
    assert store.spec.action_low == tuple(float(v) for v in ACTIONS.min(0))


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_a_diffusion_policy_replay_buffer_imports_and_round_trips(tmp_path, zarr_format):
    _diffusion_policy_buffer(tmp_path / "replay.zarr", zarr_format)
    assert main(["import", "diffusion-policy", str(tmp_path / "replay.zarr"),
                 "--out", str(tmp_path / "a.zarr")]) == 0  # fmt: skip
    first = EpisodeStore.open(tmp_path / "a.zarr")
    _check_store(first)
    assert first.metadata["imported_from"]["zarr_format"] == zarr_format
    assert main(["export", "diffusion-policy", str(tmp_path / "a.zarr"),
                 "--out", str(tmp_path / "back.zarr")]) == 0  # fmt: skip
    import zarr

    back = zarr.open_group(str(tmp_path / "back.zarr"), mode="r")
    assert back.metadata.zarr_format == 2  # what diffusion_policy (zarr 2) reads
    assert back["data/img"].dtype == np.uint8 and back["data/action"].dtype == np.float32
    import_store("diffusion-policy", str(tmp_path / "back.zarr"), tmp_path / "b.zarr")
    again = EpisodeStore.open(tmp_path / "b.zarr")
    np.testing.assert_array_equal(again.read("obs"), first.read("obs"))
    np.testing.assert_array_equal(again.read("action"), first.read("action"))
    assert again.episode_ends.tolist() == first.episode_ends.tolist()
    # the buffer's other per-step array (its 5-D state) is carried, as float32, both ways
    source = zarr.open_group(str(tmp_path / "replay.zarr"), mode="r")["data/state"][:]
    np.testing.assert_array_equal(first.read("state"), source.astype(np.float32))
    np.testing.assert_array_equal(back["data/state"][:], first.read("state"))
    np.testing.assert_array_equal(again.read("state"), first.read("state"))


def test_training_on_a_replay_buffer_points_to_the_importer(tmp_path):
    _diffusion_policy_buffer(tmp_path / "replay.zarr", 2)
    with pytest.raises(
        D2BCError, match=r"looks like a diffusion_policy replay buffer: `d2bc import"
    ):
        EpisodeStore.open(tmp_path / "replay.zarr")


def test_float_images_of_0_to_255_become_the_same_bytes(tmp_path):
    _diffusion_policy_buffer(tmp_path / "pusht.zarr", 2, float_images=True)
    _check_store(import_store("diffusion-policy", str(tmp_path / "pusht.zarr"), tmp_path / "s"))


def test_a_robomimic_hdf5_file_imports(tmp_path):
    import h5py

    path = tmp_path / "image.hdf5"
    with h5py.File(path, "w") as f:  # robomimic's layout: data/demo_K/{obs/<key>, actions}
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        starts = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])
        for k, (start, n) in enumerate(zip(starts, LENGTHS, strict=True)):
            demo = data.create_group(f"demo_{k}")
            demo.attrs["num_samples"] = n
            demo.create_dataset("obs/agentview_image", data=FRAMES[start : start + n])
            demo.create_dataset("obs/robot0_eef_pos", data=RNG.normal(size=(n, 3)))
            demo.create_dataset("actions", data=ACTIONS[start : start + n].astype(np.float64))
    store = import_store("robomimic", str(path), tmp_path / "s.zarr")
    _check_store(store)
    assert store.spec.env_id == "robomimic:Lift"
    with pytest.raises(D2BCError, match=r"data/demo_0/obs/wrist_image is missing"):
        import_store("robomimic", str(path), tmp_path / "t.zarr", obs_key="wrist_image")
    assert not (tmp_path / "t.zarr").exists()  # nothing written


@pytest.mark.skipif(importlib.util.find_spec("minari") is None, reason="needs d2bc[minari]")
def test_a_minari_dataset_from_its_data_collector_imports_and_round_trips(tmp_path, monkeypatch):
    import gymnasium as gym
    from minari import DataCollector

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = DataCollector(gym.make("CarRacing-v3"), record_infos=False)
    for seed in range(2):
        env.reset(seed=seed)
        for _ in range(6):
            env.step(env.action_space.sample())
    env.create_dataset(dataset_id="d2bc/carracing-random-v0", algorithm_name="random",
                       author="d2bc tests", author_email="-", code_permalink="-",
                       description="two short random episodes")  # fmt: skip
    store = import_store("minari", "d2bc/carracing-random-v0", tmp_path / "a.zarr")
    assert store.num_episodes == 2 and store.num_steps == 12
    assert store.spec.obs_shape == (96, 96, 3) and store.spec.env_id == "CarRacing-v3"
    assert store.spec.action_low == (-1.0, 0.0, 0.0) and store.spec.action_high == (1.0,) * 3
    assert main(["export", "minari", str(tmp_path / "a.zarr"), "--out", str(tmp_path / "out"),
                 "--dataset-id", "d2bc/back-v0"]) == 0  # fmt: skip
    again = import_store("minari", str(tmp_path / "out" / "d2bc" / "back-v0"), tmp_path / "b")
    np.testing.assert_array_equal(again.read("obs"), store.read("obs"))
    np.testing.assert_array_equal(again.read("action"), store.read("action"))
    # rewards, terminations, truncations and the environment spec come back as they were
    import minari

    source = minari.load_dataset("d2bc/carracing-random-v0")
    rewards = np.concatenate([e.rewards for e in source.iterate_episodes()]).astype(np.float32)
    assert np.any(rewards != 0)
    np.testing.assert_array_equal(store.read("reward"), rewards)
    for name in ("reward", "terminated", "truncated"):
        np.testing.assert_array_equal(again.read(name), store.read(name))
    assert again.spec.env_id == "CarRacing-v3" and again.metadata["imported_from"]["env_spec"]
    # a relative --out (its path was doubled), and a malformed id refused before any write
    monkeypatch.chdir(tmp_path)
    assert main(["export", "minari", "a.zarr", "--out", "rel", "--dataset-id", "d2bc/rel-v0"]) == 0
    relative = import_store("minari", str(tmp_path / "rel" / "d2bc" / "rel-v0"), tmp_path / "c")
    np.testing.assert_array_equal(relative.read("action"), store.read("action"))
    assert main(["export", "minari", "a.zarr", "--out", "bad", "--dataset-id", "bad id"]) == 2
    assert not (tmp_path / "bad").exists()


def test_bad_sources_are_refused_in_one_line_naming_the_file(tmp_path):
    import zarr

    root = zarr.open_group(str(tmp_path / "no-ends.zarr"), mode="w", zarr_format=2)
    root.create_array("data/img", data=FRAMES)
    root.create_array("data/action", data=ACTIONS)
    with pytest.raises(D2BCError, match=r"no-ends.zarr: no meta/episode_ends"):
        import_store("diffusion-policy", str(tmp_path / "no-ends.zarr"), tmp_path / "s")
    _diffusion_policy_buffer(tmp_path / "r.zarr", 3)
    with pytest.raises(D2BCError, match=r"no data/act; arrays: \['action', 'img', 'state'\]"):
        import_store("diffusion-policy", str(tmp_path / "r.zarr"), tmp_path / "s", action_key="act")
    (tmp_path / "plain.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(D2BCError, match=r"plain\.hdf5: not an HDF5 file"):
        import_store("robomimic", str(tmp_path / "plain.hdf5"), tmp_path / "s")
    # an existing store is never overwritten
    import_store("diffusion-policy", str(tmp_path / "r.zarr"), tmp_path / "kept.zarr")
    with pytest.raises(D2BCError, match="already exists"):
        import_store("diffusion-policy", str(tmp_path / "r.zarr"), tmp_path / "kept.zarr")
    assert not (tmp_path / "s").exists()


def test_train_on_an_imported_store_with_the_imported_preset(tmp_path, capsys):
    _diffusion_policy_buffer(tmp_path / "replay.zarr", 2)
    import_store("diffusion-policy", str(tmp_path / "replay.zarr"), tmp_path / "s.zarr")
    assert main(["train", str(tmp_path / "s.zarr"), "--preset", "imported/quick", "--policy",
                 "diffusion_2bc", "--epochs", "1", "--out", str(tmp_path / "run"), "--set",
                 "policy.diffusion.num_steps=4", "--set", "policy.diffusion.extra_steps=0"]) == 0  # fmt: skip
    saved = json.loads((tmp_path / "run" / "policy" / "config.json").read_text())
    assert saved["policy"]["obs_shape"] == [3, 24, 24] and saved["policy"]["encoder_pool"] == 1
    from d2bc.policies import load_policy

    policy = load_policy(tmp_path / "run")
    policy.reset(seed=0)
    action = policy.select_action(FRAMES[0])
    assert action.shape == (2,) and np.all(action >= ACTIONS.min(0) - 1e-6)


def _robomimic(path, lengths=(5, 4), libver="latest"):
    import h5py

    with h5py.File(path, "w", libver=libver) as f:
        for d, n in enumerate(lengths):
            g = f.create_group(f"data/demo_{d}")
            g.create_dataset("obs/agentview_image", data=np.full((n, 8, 8, 3), 7, np.uint8))
            g.create_dataset("actions", data=np.zeros((n, 2), np.float32))


def test_robomimic_edges_are_one_line_naming_the_file_and_demo(tmp_path):
    pytest.importorskip("h5py")
    _robomimic(tmp_path / "empty.hdf5", lengths=(5, 0))
    with pytest.raises(D2BCError, match=r"empty.hdf5/data/demo_1/obs/agentview_image: an episode "
                                         r"with no steps"):  # fmt: skip
        import_store("robomimic", str(tmp_path / "empty.hdf5"), tmp_path / "e.zarr")
    assert not (tmp_path / "e.zarr").exists()  # nothing written: a retry is not blocked
    _robomimic(tmp_path / "r.hdf5")
    data = bytearray((tmp_path / "r.hdf5").read_bytes())
    last = data.rfind(b"OHDR")  # the last object's header: demo_1's actions
    data[last + 6 : last + 8] = b"\xff\xff"
    (tmp_path / "damaged.hdf5").write_bytes(bytes(data))
    with pytest.raises(D2BCError, match=r"damaged.hdf5/data/demo_1: unreadable \(.*\); the file "
                                         r"is damaged"):  # fmt: skip
        import_store("robomimic", str(tmp_path / "damaged.hdf5"), tmp_path / "d.zarr")
    assert not (tmp_path / "d.zarr").exists()
    _diffusion_policy_buffer(tmp_path / "dp.zarr", 2)
    with pytest.raises(D2BCError) as caught:
        import_store("robomimic", str(tmp_path / "dp.zarr"), tmp_path / "z.zarr")
    assert "not an HDF5 file (a folder)" in str(caught.value) and "\n" not in str(caught.value)


def test_the_image_scale_is_decided_once_per_dataset(tmp_path):
    import zarr

    def buffer(path, second):
        root = zarr.open_group(str(path), mode="w", zarr_format=2)
        first = np.linspace(0, 255, 4 * 8 * 8 * 3).reshape(4, 8, 8, 3).astype(np.float32)
        root.create_array("data/img", data=np.concatenate([first, second]))
        root.create_array("data/action", data=np.zeros((8, 2), np.float32))
        root.create_array("meta/episode_ends", data=np.array([4, 8], np.int64))

    dark = np.random.default_rng(0).integers(0, 2, (4, 8, 8, 3)).astype(np.float32)  # 0 or 1
    buffer(tmp_path / "dark.zarr", dark)
    store = import_store("diffusion-policy", str(tmp_path / "dark.zarr"), tmp_path / "a.zarr")
    np.testing.assert_array_equal(store.read("obs")[4:], dark.astype(np.uint8))  # not 0/255
    buffer(tmp_path / "mixed.zarr", dark * 0.5)  # fractional: an episode in [0, 1]
    with pytest.raises(D2BCError, match=r"mixed.zarr/data/img episode 1: images in \[0, 1\] "
                                         r"while others reach 255"):  # fmt: skip
        import_store("diffusion-policy", str(tmp_path / "mixed.zarr"), tmp_path / "b.zarr")
    assert not (tmp_path / "b.zarr").exists()


def test_robomimic_rewards_and_dones_are_carried(tmp_path, capsys):
    h5py = pytest.importorskip("h5py")
    with h5py.File(tmp_path / "r.hdf5", "w") as f:
        for d, n in enumerate((3, 4)):
            g = f.create_group(f"data/demo_{d}")
            g.create_dataset("obs/agentview_image", data=np.zeros((n, 8, 8, 3), np.uint8))
            g.create_dataset("actions", data=np.zeros((n, 2), np.float32))
            g.create_dataset("rewards", data=np.arange(n, dtype=np.float64))
            g.create_dataset("dones", data=(np.arange(n) == n - 1).astype(np.int64))
    store = import_store("robomimic", str(tmp_path / "r.hdf5"), tmp_path / "s.zarr")
    np.testing.assert_array_equal(store.read("reward"), [0, 1, 2, 0, 1, 2, 3])
    np.testing.assert_array_equal(store.read("done"), [0, 0, 1, 0, 0, 0, 1])
    assert main(["export", "diffusion-policy", str(tmp_path / "s.zarr"), "--out",
                 str(tmp_path / "dp.zarr")]) == 0  # fmt: skip
    import zarr

    np.testing.assert_array_equal(zarr.open_group(str(tmp_path / "dp.zarr"), mode="r")["data/reward"][:],
                                  store.read("reward"))  # fmt: skip
