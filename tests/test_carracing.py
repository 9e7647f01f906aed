"""CarRacing: the policy's view, the scripted expert, keyboard teleop (headless), end to end."""

from __future__ import annotations

import argparse
import os

import numpy as np
import pytest

from d2bc.cli import main
from d2bc.data.dataset import StackedFrameDataset
from d2bc.data.frames import FrameStack
from d2bc.data.store import EpisodeStore
from d2bc.envs.carracing.env import make_carracing, make_policy_env
from d2bc.envs.carracing.expert import CarRacingExpert
from d2bc.envs.carracing.record import Keyboard, collect_expert, teleop
from d2bc.errors import D2BCError
from d2bc.experiments import carracing
from d2bc.report.tables import read_csv


def test_policy_view_is_four_stacked_grayscale_frames_like_training():
    env = make_policy_env()
    assert env.observation_space.shape == (4, 96, 96)
    raw = make_carracing()
    obs, _ = env.reset(seed=3)
    frame, _ = raw.reset(seed=3)
    oracle = FrameStack(4, grayscale=True, start="first")  # gymnasium pads with the reset frame
    np.testing.assert_array_equal(obs, oracle.reset(frame))
    assert obs.dtype == np.uint8 and all(np.array_equal(obs[0], obs[i]) for i in range(4))
    for _ in range(6):
        action = np.array([0.3, 0.5, 0.0], np.float32)
        obs, *_ = env.step(action)
        frame, *_ = raw.step(action)
        np.testing.assert_array_equal(obs, oracle.push(frame))
    assert not np.array_equal(obs[0], obs[3])  # the stack moves, oldest frame first


def test_expert_scores_above_900_on_seeded_tracks():
    env, expert = make_carracing(), CarRacingExpert()
    for seed in (0, 1, 2):
        env.reset(seed=seed)
        expert.reset(env)
        score, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(expert.act())
            score += reward
            done = terminated or truncated
        assert score > 900, (seed, score)
        assert terminated  # the lap was completed before the time limit


def test_teleop_records_scripted_keys_headless(tmp_path, monkeypatch):
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    import pygame

    def script(step: int) -> list:
        if step == 0:
            return [pygame.event.Event(pygame.KEYDOWN, key=pygame.K_UP)]
        if step == 30:
            return [pygame.event.Event(pygame.KEYDOWN, key=pygame.K_LEFT)]
        if step == 40:
            return [pygame.event.Event(pygame.KEYUP, key=pygame.K_LEFT)]
        if step == 60:
            return [pygame.event.Event(pygame.KEYDOWN, key=pygame.K_ESCAPE)]
        return []

    path = tmp_path / "human.zarr"
    store = teleop(path, episodes=1, keyboard=Keyboard(scale=1, fps=0, script=script))
    assert store.num_episodes == 0  # Esc stops and discards the unfinished episode
    # With the time limit cut short, one full episode is recorded and kept.
    monkeypatch.setattr("d2bc.envs.carracing.record.make_carracing",
                        lambda: __import__("gymnasium").wrappers.TimeLimit(make_carracing(), 50))  # fmt: skip
    store = teleop(path, episodes=1, keyboard=Keyboard(scale=1, fps=0, script=script))
    assert store.num_episodes == 1 and store.num_steps == 50
    actions = store.read("action")
    assert (actions[:, 1] == 1.0).all()  # gas held from the first frame
    np.testing.assert_array_equal(actions[30:40, 0], -1.0)  # left for ten frames
    assert (actions[:30, 0] == 0).all() and (actions[40:, 0] == 0).all()
    assert store.read("obs").shape == (50, 96, 96, 3)
    # The recording trains like the expert's: 4-frame grayscale stacks.
    data = StackedFrameDataset(store, frame_stack=4, grayscale=True)
    assert data.get_batch(np.arange(4))["obs"].shape == (4, 4, 96, 96)
    assert os.environ["SDL_VIDEODRIVER"] == "dummy"


def test_expert_collection_keeps_only_successes_and_resumes(tmp_path, monkeypatch):
    path = tmp_path / "expert.zarr"
    store, tried = collect_expert(path, 1, [0, 1], min_score=900, progress=False)
    assert store.num_episodes == 1 and [t["seed"] for t in tried] == [0]
    assert store.read("reward").sum() > 900
    store, tried = collect_expert(path, 1, [0, 1], min_score=900, progress=False)
    assert store.num_episodes == 1 and len(tried) == 1  # nothing redone


def test_tiny_end_to_end(tmp_path, monkeypatch):
    tiny = carracing.CarRacingPreset(
        "carracing/quick", episodes=1, trainings=1, eval_tracks=2, max_steps=40,
        overrides=("train.epochs=1", "train.batch_size=64", "train.device=cpu",
                   "policy.encoder_channels=[8,16]", "policy.num_heads=2",
                   "policy.diffusion.num_steps=5"),
    )  # fmt: skip
    monkeypatch.setitem(carracing.PRESETS, "tiny", tiny)
    out = tmp_path / "cr"
    args = argparse.Namespace(out=str(out), preset="tiny", seed=0, data_dir=None, no_progress=True)
    assert carracing.EXPERIMENT.reproduce(args) == 0
    assert EpisodeStore.open(out / "data" / "train.zarr").num_episodes == 1
    rows = read_csv(out / "results.csv")
    assert {r["method"] for r in rows} == {"expert", "MSE-BC", "Diffusion-BC", "Diffusion-2BC"}
    assert all(int(r["steps"]) == 40 for r in rows) and len(rows) == 8
    seeds = {int(r["track_seed"]) for r in rows}
    assert seeds == set(carracing.evaluation_seeds(0, 2))
    assert not seeds & set(carracing.collection_seeds(0))
    page = (out / "report.md").read_text()
    assert "Table S1" in page and "638.79" in page
    assert (out / "figures" / "reward_histograms.png").is_file()
    assert (out / "figures" / "cumulative_reward.png").is_file()
    # A rerun reuses every model's episodes; another model in a folder of the same name is refused.
    assert carracing.EXPERIMENT.reproduce(args) == 0
    assert read_csv(out / "results.csv") == rows
    weights = out / "runs" / "mse-bc-0" / "policy" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(D2BCError, match=r"mse-bc-0\.npz: holds episodes of other weights"):
        carracing.evaluate_stage(out, [out / "runs" / "mse-bc-0"], tiny, 0, False)


@pytest.mark.parametrize("preset", ["paper", "quick"])
def test_presets_resolve(preset):
    config = carracing.PRESETS[preset].run_config().validate()
    assert config.policy.obs_shape == (4, 96, 96) and config.policy.action_dim == 3


def test_a_tracks_episode_does_not_depend_on_the_other_tracks():
    """Through the shared runner every track is in every policy call: a deterministic policy's
    rewards on a track are the same alone and beside another track, and a stochastic policy's
    episodes repeat exactly for the same seed."""
    from dataclasses import replace

    import torch

    from d2bc.policies import PolicyConfig, build_policy
    from d2bc.policies.observation import ObservationSpec

    spec = ObservationSpec(4, True, "first", "CarRacing-v3", (4, 96, 96))
    config = PolicyConfig(kind="mse_bc", obs_shape=(4, 96, 96), action_dim=3,
                          action_low=(-1.0, 0.0, 0.0), action_high=(1.0, 1.0, 1.0),
                          action_names=("steer", "gas", "brake"), encoder_channels=(8, 16),
                          encoder_pool=2, mse_hidden=(32,), num_heads=2)  # fmt: skip
    torch.manual_seed(0)
    policy = build_policy(config).eval()
    pair = carracing.rollout_policy(policy, [5, 6], spec, 0, False, "pair", max_steps=25)
    alone = carracing.rollout_policy(policy, [5], spec, 0, False, "alone", max_steps=25)
    np.testing.assert_array_equal(pair[0], alone[0])
    assert not np.array_equal(pair[0], pair[1])  # two tracks, two reward sequences
    stochastic = build_policy(replace(config, kind="diffusion_bc")).eval()
    first = carracing.rollout_policy(stochastic, [5, 6], spec, 3, False, "s", max_steps=25)
    again = carracing.rollout_policy(stochastic, [5, 6], spec, 3, False, "s", max_steps=25)
    np.testing.assert_array_equal(first, again)


def test_teleop_without_a_display_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    out = tmp_path / "human.zarr"
    assert main(["teleop", "--out", str(out), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "teleop needs a display" in err[0], err
    assert not out.exists()
