"""Claw: generator determinism and masks, the metric on hand-built cases, a tiny end-to-end run."""

from __future__ import annotations

import argparse
import csv
import json
import math

import numpy as np
import pytest
import torch
from scipy.ndimage import binary_dilation, distance_transform_edt

from d2bc.data.store import EpisodeStore
from d2bc.envs.claw import ClawGenerator, ClawScene, mode_coverage, nearest_valid_distance
from d2bc.envs.claw.dataset import collect_claw, eval_scenes
from d2bc.envs.claw.generator import COLOURS, MASK_SIZE, fixed_background
from d2bc.hardware import precision_name
from d2bc.report import paper_values


def test_generator_is_deterministic_for_a_seed():
    a, b = ClawGenerator(7).scene(), ClawGenerator(7).scene()
    assert np.array_equal(a.image, b.image) and np.array_equal(a.mask, b.mask)
    c = ClawGenerator(8).scene()
    assert not np.array_equal(a.image, c.image)


def test_scenes_have_one_to_three_distinct_non_touching_objects():
    gen = ClawGenerator(0)
    counts = set()
    for _ in range(60):
        scene = gen.scene()
        counts.add(scene.num_objects)
        assert 1 <= scene.num_objects <= 3 and len(set(scene.shapes)) == scene.num_objects
        assert set(np.unique(scene.labels)) == {-1, *range(scene.num_objects)}
        assert np.array_equal(scene.mask, scene.labels >= 0)
    assert counts == {1, 2, 3}


def test_mask_matches_rendered_objects():
    scene = ClawGenerator(3).scene(3)
    background = (fixed_background() * 255).reshape(32, 2, 32, 2, 3).mean(axis=(1, 3))
    changed = np.abs(scene.image.astype(float) - background).sum(-1) > 30  # 32x32
    mask32 = scene.mask.reshape(32, 2, 32, 2).any(axis=(1, 3))
    core32 = scene.mask.reshape(32, 2, 32, 2).all(axis=(1, 3))
    assert np.all(changed[core32])  # fully covered pixels show an object colour
    near_mask = binary_dilation(mask32, iterations=1)  # anti-aliased edges bleed by < 1 px
    assert not np.any(changed & ~near_mask)  # nothing drawn away from the objects
    for k, shape in enumerate(scene.shapes):
        rows, cols = np.nonzero(scene.labels.reshape(32, 2, 32, 2).min(axis=(1, 3)) == k)
        if len(rows):
            colour = scene.image[rows[0], cols[0]] / 255
            assert np.allclose(colour, COLOURS[shape], atol=0.02)


def test_sampled_training_actions_lie_inside_their_mask():
    gen = ClawGenerator(5)
    for _ in range(50):
        scene = gen.scene()
        action = gen.valid_action(scene)
        assert nearest_valid_distance(action[None], scene.mask)[0] == 0.0


def _scene_with_squares(*boxes) -> ClawScene:
    labels = np.full((MASK_SIZE, MASK_SIZE), -1, np.int8)
    for k, (r0, r1, c0, c1) in enumerate(boxes):
        labels[r0:r1, c0:c1] = k
    return ClawScene(np.zeros((32, 32, 3), np.uint8), labels >= 0, labels, ("block",) * len(boxes))


def test_metric_on_hand_built_cases():
    scene = _scene_with_squares((10, 20, 10, 20), (40, 50, 40, 50))
    inside = np.array([[15 / 64, 15 / 64], [45.2 / 64, 41.9 / 64]])
    assert np.all(nearest_valid_distance(inside, scene.mask) == 0)
    # Straight right of the first square: nearest centre is column 19.5 at the same row.
    assert nearest_valid_distance(np.array([[25.5 / 64, 15.5 / 64]]), scene.mask)[
        0
    ] == pytest.approx(6.0)
    # Diagonal from the second square's corner (pixel centre 49.5, 49.5).
    d = nearest_valid_distance(np.array([[52.5 / 64, 53.5 / 64]]), scene.mask)[0]
    assert d == pytest.approx(5.0)


def test_metric_agrees_with_a_distance_transform_at_pixel_centres():
    scene = ClawGenerator(11).scene(3)
    edt = distance_transform_edt(~scene.mask)
    rows, cols = np.meshgrid(np.arange(MASK_SIZE), np.arange(MASK_SIZE), indexing="ij")
    points = np.stack([(cols.ravel() + 0.5) / 64, (rows.ravel() + 0.5) / 64], 1)
    ours = nearest_valid_distance(points, scene.mask).reshape(MASK_SIZE, MASK_SIZE)
    np.testing.assert_allclose(ours, edt, atol=1e-9)


def test_mode_coverage():
    scene = _scene_with_squares((10, 20, 10, 20), (40, 50, 40, 50))
    on_first = np.tile([[15 / 64, 15 / 64]], (100, 1))
    assert mode_coverage(on_first, scene) == 0.5
    both = np.concatenate([on_first[:90], np.tile([[45 / 64, 45 / 64]], (10, 1))])
    assert mode_coverage(both, scene) == 1.0
    between = np.tile([[32 / 64, 32 / 64]], (100, 1))  # the mean of the two modes
    assert mode_coverage(between, scene) == 0.0


def test_collection_resumes_to_the_same_data(tmp_path):
    full = collect_claw(tmp_path / "full.zarr", 1200, seed=1, progress=False)
    collect_claw(tmp_path / "part.zarr", 500, seed=1, progress=False)
    part = collect_claw(tmp_path / "part.zarr", 1200, seed=1, progress=False)
    assert part.num_episodes == full.num_episodes == 1200
    assert np.array_equal(part.read("obs"), full.read("obs"))
    assert np.array_equal(part.read("action"), full.read("action"))


def test_eval_scenes_cover_one_two_three_objects():
    scenes = eval_scenes(0)
    assert [s.num_objects for s in scenes] == [1, 1, 2, 2, 3, 3, 3]


TINY = dict(
    num_pairs=200,
    run_preset="claw/quick",
    samples_per_scene=20,
    overrides=(
        "train.epochs=1",
        "train.batch_size=50",
        "policy.encoder_channels=[8,16]",
        "policy.num_heads=2",
        "policy.diffusion.num_steps=5",
        "policy.diffusion.extra_steps=2",
    ),
)


def run_tiny(out, monkeypatch, seed=0):
    from d2bc.experiments import claw

    monkeypatch.setitem(claw.PRESETS, "tiny", claw.ClawPreset(**TINY))
    args = argparse.Namespace(out=str(out), preset="tiny", seed=seed, no_progress=True)
    assert claw.EXPERIMENT.reproduce(args) == 0
    with open(out / "results.csv") as f:
        return list(csv.DictReader(f))


def test_tiny_end_to_end_run_writes_results(tmp_path, monkeypatch):

    rows = run_tiny(tmp_path / "claw", monkeypatch)
    assert len(rows) == 8
    assert {"method", "data_fraction", "mean_distance", "mode_coverage"} <= rows[0].keys()
    assert {r["method"] for r in rows} == set(paper_values.CLAW)
    assert {float(r["data_fraction"]) for r in rows} == {1.0, 0.9}
    assert all(float(r["mean_distance"]) >= 0 for r in rows)
    assert (tmp_path / "claw" / "figures" / "samples_mse-bc-100.png").is_file()
    page = (tmp_path / "claw" / "results.md").read_text()
    assert "| MSE-BC | 100% |" in page
    assert (
        "## Training" in page
        and "| Diffusion-2BC (fixed 0.3), 90% data | diffusion-2bc-fixed-90 |" in page
    )
    store = EpisodeStore.open(tmp_path / "claw" / "data" / "train.zarr")
    assert store.num_episodes == 200
    # Rerunning the finished experiment reuses every stage's output and reports the same.
    assert run_tiny(tmp_path / "claw", monkeypatch) == rows


def test_same_seed_same_data_and_metrics(tmp_path, monkeypatch):
    a = run_tiny(tmp_path / "a", monkeypatch)
    b = run_tiny(tmp_path / "b", monkeypatch)
    assert a == b
    da = EpisodeStore.open(tmp_path / "a" / "data" / "train.zarr").read("obs")
    db = EpisodeStore.open(tmp_path / "b" / "data" / "train.zarr").read("obs")
    assert np.array_equal(da, db)


def test_evaluate_a_checkpoint(tmp_path, monkeypatch):
    from d2bc.cli import main

    run_tiny(tmp_path / "c", monkeypatch)
    checkpoint = tmp_path / "c" / "runs" / "mse-bc-100" / "checkpoints" / "epoch_0001"
    assert (
        main(
            ["evaluate", "claw", str(checkpoint), "--out", str(tmp_path / "c"), "--preset", "tiny"]
        )
        == 0
    )
    with open(tmp_path / "c" / "results.csv") as f:
        rows = list(csv.DictReader(f))
    # The checkpoint's row first; the eight runs evaluated by `reproduce` are kept.
    assert rows[0]["run"] == "mse-bc-100-epoch_0001" and rows[0]["epoch"] == "1"
    assert len(rows) == 9 and len({r["run"] for r in rows}) == 9
    assert rows[0]["inference_precision"] == precision_name("auto", torch.device("cpu"))
    # Evaluated again at another precision: the row says so and replaces the earlier one.
    other = "fp32" if rows[0]["inference_precision"] == "bf16" else "bf16"
    args = ["evaluate", "claw", str(checkpoint), "--out", str(tmp_path / "c"), "--preset", "tiny"]
    assert main([*args, "--inference-precision", other]) == 0
    with open(tmp_path / "c" / "results.csv") as f:
        again = list(csv.DictReader(f))
    assert again[0]["run"] == rows[0]["run"] and again[0]["inference_precision"] == other
    assert len(again) == 9


def test_exact_distance_to_the_valid_region_has_no_half_pixel_floor():
    from d2bc.envs.claw.metrics import exact_valid_distance

    scene = _scene_with_squares((10, 20, 10, 20))  # rows 10-19, columns 10-19: x, y in [10, 20]
    points = np.array([[25.5, 15.5], [20.25, 15.0], [15.0, 15.0], [23.0, 24.0]]) / 64
    np.testing.assert_allclose(
        exact_valid_distance(points, scene.mask), [5.5, 0.25, 0.0, 5.0], atol=1e-9
    )
    centres = nearest_valid_distance(points, scene.mask)
    assert centres[0] == pytest.approx(6.0) and centres[1] == pytest.approx(math.hypot(0.75, 0.5))


def test_sample_sweep_scores_each_policy_under_each_sampler_it_takes(tmp_path, monkeypatch, capsys):
    """`d2bc sample-sweep claw`: a row per policy and sampler of its family (the deterministic
    policy once), the quality columns and both latencies, a page and its figure; a sampler
    the schedule cannot run is refused before any work."""
    from d2bc.cli import main
    from d2bc.experiments import claw

    kinds = ("mse_bc", "diffusion_bc", "flow_2bc")
    monkeypatch.setitem(claw.PRESETS, "tiny", claw.ClawPreset(**{**TINY, "fractions": (1.0,),
                                                                 "kinds": kinds}))  # fmt: skip
    args = argparse.Namespace(out=str(tmp_path / "c"), preset="tiny", seed=0, no_progress=True)
    assert claw.EXPERIMENT.reproduce(args) == 0
    runs = [str(tmp_path / "c" / "runs" / f"{slug}-100") for slug in
            ("mse-bc", "diffusion-bc", "flow-2bc-exp")]  # fmt: skip
    out = tmp_path / "sweep"
    samplers = ["ddpm", "ddim-2", "euler-2", "midpoint-1"]
    command = ["sample-sweep", "claw", *runs, "--out", str(out), "--repeats", "2",
               "--samples", "8", "--no-progress", "--samplers"]  # fmt: skip
    assert main([*command, *samplers]) == 0
    with open(out / "sample_sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["method"], r["sampler"]) for r in rows] == [
        ("MSE-BC", "(deterministic)"), ("Diffusion-BC", "ddpm"), ("Diffusion-BC", "ddim-2"),
        ("Flow-2BC", "euler-2"), ("Flow-2BC", "midpoint-1"),
    ]  # fmt: skip
    assert [r["network_passes"] for r in rows] == ["1", "5", "2", "2", "2"]  # ddpm: T = 5
    assert [r["chain"] for r in rows[1:]] == ["compiled chain"] * 3 + ["compiled step"]
    for row in rows:
        assert 0 <= float(row["mode_coverage"]) <= 1 and float(row["mean_distance"]) >= 0
        assert float(row["ms_per_action_batch1"]) > 0 and float(row["ms_per_action_batch32"]) > 0
    assert (out / "figures" / "sample_sweep.png").is_file()
    assert "| Flow-2BC | flow-2bc-exp-100 | midpoint-1 |" in (out / "sample_sweep.md").read_text()
    before = (out / "sample_sweep.csv").read_bytes()
    capsys.readouterr()
    assert main([*command, "ddim-9"]) == 2
    assert "diffusion.ddim_steps = 9 is invalid" in capsys.readouterr().err
    assert main([*command, "ddim9"]) == 2
    assert "sampler 'ddim9' is invalid" in capsys.readouterr().err
    assert (out / "sample_sweep.csv").read_bytes() == before  # nothing written


def test_claw_alpha_trains_every_schedule_beside_diffusion_bc(tmp_path, monkeypatch):
    from d2bc.experiments import claw, claw_alpha

    tiny = {**TINY, "fractions": (1.0,), "kinds": claw_alpha.KINDS, "alphas": claw_alpha.SCHEDULES}
    monkeypatch.setitem(claw_alpha.PRESETS, "tiny", claw.ClawPreset(**tiny))
    args = argparse.Namespace(out=str(tmp_path / "a"), preset="tiny", seed=0, no_progress=True)
    assert claw_alpha.EXPERIMENT.reproduce(args) == 0
    with open(tmp_path / "a" / "results.csv") as f:
        methods = sorted(r["method"] for r in csv.DictReader(f))
    assert methods == sorted(
        ["Diffusion-BC", "Diffusion-2BC (exponential)", "Diffusion-2BC (cosine)",
         "Diffusion-2BC (linear)", *(f"Diffusion-2BC (fixed {v})" for v in (0.1, 0.3, 0.5, 0.7))]
    )  # fmt: skip
    config = json.loads((tmp_path / "a" / "runs" / "diffusion-2bc-cosine-100" / "config.json")
                        .read_text())  # fmt: skip
    assert config["run"]["train"]["alpha"]["name"] == "cosine"
