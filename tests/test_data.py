"""Episode store round trip and crash safety; frame stacking; subsets and splits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import make_store
from d2bc.data.dataset import StackedFrameDataset, choose_episodes, split_episodes
from d2bc.data.frames import stack_indices, to_grayscale
from d2bc.data.store import EpisodeStore, EpisodeWriter, StoreSpec
from d2bc.errors import D2BCError


def test_round_trip(tmp_path):
    make_store(tmp_path / "s.zarr")
    store = EpisodeStore.open(tmp_path / "s.zarr")
    assert store.num_episodes == 3 and store.num_steps == 12
    assert store.episode_ends.tolist() == [5, 8, 12]
    ep = store.episode(1)
    assert ep["obs"].shape == (3, 16, 16) and ep["obs"][0, 0, 0] == 5
    assert ep["speed"].tolist() == [0, 1, 2]
    assert store.spec.control_hz == 10.0 and store.metadata["seed"] == 0
    summary = store.summary()
    assert summary["episodes"] == 3 and summary["steps"] == 12 and "created" in summary["metadata"]


def test_crash_mid_episode_keeps_finished_episodes(tmp_path):
    store = make_store(tmp_path / "s.zarr")
    writer = EpisodeWriter(store)
    for i in range(4):
        writer.add(np.full((16, 16), 200, np.uint8), [0.1], speed=float(i))
    # Simulate a crash after the steps were written but before the commit record.
    for name, values in {
        "obs": np.full((4, 16, 16), 200, np.uint8),
        "action": np.zeros((4, 1), np.float32),
        "speed": np.zeros(4, np.float32),
    }.items():
        store.group[f"data/{name}"].append(values)
    del writer  # the process dies: the buffered episode is gone
    reopened = EpisodeStore.open(tmp_path / "s.zarr", mode="a")
    assert reopened.num_episodes == 3 and reopened.num_steps == 12
    assert reopened.read("obs").shape[0] == 12
    # The next collection appends after the committed steps, overwriting the orphans.
    writer = EpisodeWriter(reopened)
    writer.add(np.full((16, 16), 77, np.uint8), [0.5], speed=1.0)
    assert writer.commit() == 1
    final = EpisodeStore.open(tmp_path / "s.zarr")
    assert final.episode_ends.tolist() == [5, 8, 12, 13]
    assert final.episode(3)["obs"][0, 0, 0] == 77
    assert final.read("obs").shape[0] == 13


def test_exception_inside_an_episode_discards_only_it(tmp_path):
    store = make_store(tmp_path / "s.zarr")
    writer = EpisodeWriter(store)
    with pytest.raises(RuntimeError):
        for i in range(10):
            writer.add(np.zeros((16, 16), np.uint8), [0.0], speed=0.0)
            if i == 5:
                raise RuntimeError("simulator crashed")
    writer.discard()
    assert EpisodeStore.open(tmp_path / "s.zarr").num_episodes == 3


def test_validation_errors_name_path_and_field(tmp_path):
    store = make_store(tmp_path / "s.zarr")
    with pytest.raises(D2BCError, match=r"obs must be uint8 of shape \(2, 16, 16\)"):
        store.append_episodes(
            [2], np.zeros((2, 16, 16), np.float32), np.zeros((2, 1)), {"speed": np.zeros(2)}
        )
    with pytest.raises(D2BCError, match="extras"):
        store.append_episodes([2], np.zeros((2, 16, 16), np.uint8), np.zeros((2, 1)), {})
    store.group["data/action"].resize((3, 1))
    with pytest.raises(D2BCError, match=r"data/action has 3 steps but episode_ends records 12"):
        EpisodeStore.open(tmp_path / "s.zarr")
    store.group["data/action"].resize((12, 1))
    del store.group["data/speed"]
    with pytest.raises(D2BCError, match="missing array 'data/speed'"):
        EpisodeStore.open(tmp_path / "s.zarr")
    with pytest.raises(D2BCError, match="no episode store here"):
        EpisodeStore.open(tmp_path / "elsewhere.zarr")
    with pytest.raises(D2BCError, match="already exists"):
        EpisodeStore.create(tmp_path / "s.zarr", store.spec)


def test_stack_indices_never_cross_episodes():
    table = stack_indices(np.array([3, 5]), 4, "first")
    assert table.tolist() == [
        [0, 0, 0, 0],
        [0, 0, 0, 1],
        [0, 0, 1, 2],
        [3, 3, 3, 3],
        [3, 3, 3, 4],
    ]


def test_dataset_stacks_oldest_first_from_the_episode_start(store):
    data = StackedFrameDataset(store, frame_stack=4)
    assert len(data) == 12 and data.obs_shape == (4, 16, 16)
    batch = data.get_batch(np.array([0, 6, 11]))
    firsts = batch["obs"][:, :, 0, 0].tolist()  # frame value == global step
    assert firsts == [[0, 0, 0, 0], [6, 6, 6, 6], [8, 9, 10, 11]]  # the current frame at first
    first = StackedFrameDataset(store, frame_stack=4, stack_start="first")
    assert first.get_batch(np.array([6]))["obs"][0, :, 0, 0].tolist() == [5, 5, 5, 6]
    assert batch["action"].shape == (3, 1)


def test_dataset_episode_subset_and_batches(store):
    data = StackedFrameDataset(store, frame_stack=2, episodes=[0, 2])
    assert len(data) == 9
    seen = np.concatenate([b["obs"][:, -1, 0, 0].numpy() for b in data.batches(4)])
    assert sorted(seen.tolist()) == [0, 1, 2, 3, 4, 8, 9, 10, 11]


@pytest.mark.parametrize(
    "batch, ranks, sizes", [(4, 1, [4, 4]), (3, 1, [3, 3, 3]), (5, 1, [5, 4]), (3, 2, [2, 2, 2])]
)
def test_a_last_batch_below_the_smallest_is_dropped_and_counted(store, batch, ranks, sizes):
    data = StackedFrameDataset(store, frame_stack=2, episodes=[0, 2])  # 9 samples
    order = torch.Generator().manual_seed(0)
    got = [len(b["action"]) for b in data.batches(batch, order, part=(0, ranks), smallest=2)]
    assert got == sizes and data.num_batches(batch, ranks, smallest=2) == len(sizes)
    assert data.num_batches(4) == 3 and len(list(data.batches(4))) == 3  # by default kept


def test_rgb_frames_grayscale_once_or_kept_as_channels(tmp_path):
    spec = StoreSpec("rgb-v0", (4, 4, 3), ("x",), (0.0,), (1.0,))
    store = EpisodeStore.create(tmp_path / "rgb.zarr", spec)
    frames = np.zeros((2, 4, 4, 3), np.uint8)
    frames[..., 0] = 255
    store.append_episodes([2], frames, np.zeros((2, 1)))
    gray = StackedFrameDataset(store, frame_stack=2, grayscale=True)
    assert gray.obs_shape == (2, 4, 4) and int(gray.frames[0, 0, 0, 0]) == 76  # round(0.299 * 255)
    colour = StackedFrameDataset(store, frame_stack=1, grayscale=False)
    assert colour.obs_shape == (3, 4, 4)
    assert colour.get_batch(np.array([0]))["obs"][0, :, 0, 0].tolist() == [255, 0, 0]


def test_grayscale_weights():
    px = np.array([[[10, 200, 30]]], np.uint8)
    assert to_grayscale(px)[0, 0] == round(0.299 * 10 + 0.587 * 200 + 0.114 * 30)


def test_subset_and_split_are_deterministic():
    a = choose_episodes(100, 0.9, seed=3)
    assert len(a) == 90 and np.array_equal(a, choose_episodes(100, 0.9, seed=3))
    assert not np.array_equal(a, choose_episodes(100, 0.9, seed=4))
    train, val = split_episodes(a, 0.2, seed=3)
    assert len(val) == 18 and len(train) == 72
    assert not set(train) & set(val) and set(train) | set(val) == set(a)
    t2, v2 = split_episodes(a, 0.2, seed=3)
    assert np.array_equal(train, t2) and np.array_equal(val, v2)
    with pytest.raises(D2BCError, match=r"data fraction = 1\.5 is invalid"):
        choose_episodes(10, 1.5)


class _Killed(Exception):
    """Stands in for kill -9 at one file write (zarr writes each file atomically)."""


def _kill_at_write(monkeypatch, n: int) -> list[str]:
    from zarr.storage import LocalStore

    original, writes = LocalStore.set, []

    async def dying(self, key, value):
        if len(writes) == n:
            raise _Killed(key)
        writes.append(key)
        return await original(self, key, value)

    monkeypatch.setattr(LocalStore, "set", dying)
    return writes


def test_a_kill_at_every_write_of_an_append_keeps_every_committed_episode(tmp_path, monkeypatch):
    points = 0
    for n in range(100):
        path = tmp_path / f"s{n}.zarr"
        make_store(path)
        before = EpisodeStore.open(path).read("obs").copy()
        store = EpisodeStore.open(path, mode="a")
        writes = _kill_at_write(monkeypatch, n)
        try:
            store.append_episodes(
                [2, 3], np.full((5, 16, 16), 99, np.uint8), np.zeros((5, 1)),
                {"speed": np.zeros(5)},
            )  # fmt: skip
            killed = False
        except _Killed:
            killed = True
        monkeypatch.undo()
        reopened = EpisodeStore.open(path, mode="a")
        assert reopened.num_episodes in (3, 5), (n, writes)  # all of the append or none of it
        assert np.array_equal(reopened.read("obs")[:12], before)
        if killed:
            assert reopened.num_episodes == 3
        reopened.append_episodes(
            [1], np.full((1, 16, 16), 7, np.uint8), np.zeros((1, 1)), {"speed": np.zeros(1)}
        )
        final = EpisodeStore.open(path)
        assert final.episode(-1)["obs"][0, 0, 0] == 7 and final.num_steps in (13, 18)
        if not killed:
            break
        points += 1
    assert points >= 5  # obs, action, speed, episode_ends (shape and data), the commit record


def test_a_store_from_before_the_commit_record_drops_a_torn_tail(tmp_path):
    store = make_store(tmp_path / "s.zarr")
    del store.group.attrs["committed"]
    ends = store.group["meta/episode_ends"]
    ends.resize((4,))  # the torn append: a new shape, its data never written (reads as 0)
    reopened = EpisodeStore.open(tmp_path / "s.zarr", mode="a")
    assert reopened.episode_ends.tolist() == [5, 8, 12]
    reopened.append_episodes(
        [2], np.zeros((2, 16, 16), np.uint8), np.zeros((2, 1)), {"speed": np.zeros(2)}
    )
    assert EpisodeStore.open(tmp_path / "s.zarr").episode_ends.tolist() == [5, 8, 12, 14]


def test_leftover_temporary_files_are_removed_on_the_next_append(tmp_path):
    make_store(tmp_path / "s.zarr")
    partial = tmp_path / "s.zarr" / "data" / "obs" / "zarr.0123abcd.partial"
    partial.write_bytes(b"half")
    EpisodeStore.open(tmp_path / "s.zarr")  # reading leaves the folder alone
    assert partial.exists()
    EpisodeStore.open(tmp_path / "s.zarr", mode="a")
    assert not partial.exists()


def test_damaged_or_impossible_values_are_refused_by_name(tmp_path):
    store = make_store(tmp_path / "s.zarr")
    frames, speed = np.zeros((2, 16, 16), np.uint8), {"speed": np.zeros(2)}
    with pytest.raises(D2BCError, match=r"action step 1 is \[nan\]: expected finite"):
        store.append_episodes([2], frames, np.array([[0.0], [np.nan]]), speed)
    with pytest.raises(D2BCError, match=r"action 'a0' at step 0 is 3: expected within .*\[-1, 1\]"):
        store.append_episodes([2], frames, np.array([[3.0], [0.0]]), speed)
    with pytest.raises(D2BCError, match=r"speed step 0 is inf"):
        store.append_episodes([2], frames, np.zeros((2, 1)), {"speed": np.array([np.inf, 0])})
    assert EpisodeStore.open(tmp_path / "s.zarr").num_steps == 12  # nothing was written
    chunk = next((tmp_path / "s.zarr" / "data" / "obs" / "c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.unlink()
    with pytest.raises(D2BCError, match=r"data/obs is missing chunk file\(s\) \['c/0/0/0'\]"):
        EpisodeStore.open(tmp_path / "s.zarr")


def test_check_reads_every_chunk_and_names_a_corrupt_one(tmp_path):
    store = make_store(tmp_path / "s.zarr")
    assert EpisodeStore.open(tmp_path / "s.zarr").check()["data/obs"] >= 1
    chunk = tmp_path / "s.zarr" / "data" / "obs" / "c" / "0" / "0" / "0"
    chunk.write_bytes(b"not blosc")
    with pytest.raises(D2BCError, match=r"data/obs rows 0\.\.11 cannot be decoded"):
        EpisodeStore.open(tmp_path / "s.zarr").check()
    del store
