"""The CARLA experiments: demonstrations, batched sweeps (resume, top-k transfer), diversity, report."""

from __future__ import annotations

import argparse
import json
import shutil
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import tiny_policy_config
from d2bc.cli import main
from d2bc.data.store import EpisodeStore
from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.demonstrations import (
    MANOEUVRES,
    collect_driving,
    demonstration_config,
    junction_manoeuvres,
    route_free_routes,
    training_route,
)
from d2bc.envs.driving.diversity import (
    decision_sequence,
    diversity,
    mean_pairwise_distance,
    route_entropy,
)
from d2bc.envs.driving.env import load_town
from d2bc.envs.driving.routes import route_from_nodes
from d2bc.errors import D2BCError
from d2bc.evaluate.rollouts import Rollout
from d2bc.evaluate.sweep import Checkpoint, RolloutLog, sweep, top_checkpoints
from d2bc.experiments import driving
from d2bc.experiments.carla_free import EXPERIMENT as FREE
from d2bc.experiments.carla_route import EXPERIMENT as ROUTE
from d2bc.experiments.common import training_seed
from d2bc.hardware import precision_name
from d2bc.policies import build_policy, save_policy
from d2bc.report.tables import read_csv
from d2bc.runs import RunDir
from test_driving import DATA
from test_seeds import table_row

TINY = (
    "train.epochs=2",
    "train.checkpoint_every=1",
    "train.batch_size=16",
    "train.device=cpu",
    "policy.obs_shape=[4,48,48]",
    "policy.encoder_channels=[8,16]",
    "policy.encoder_pool=2",
    "policy.num_heads=2",
    "policy.diffusion.num_steps=5",
)


@pytest.fixture(scope="module")
def town01():
    return load_town("Town01", DATA)[0]


# ---------------------------------------------------------------------- demonstrations
def test_route_free_routes_cover_every_manoeuvre_deterministically(town01):
    routes = route_free_routes(town01, seed=0)
    assert len(routes) == 34
    kinds = Counter(r.name.split("-")[2] for r in routes)
    assert set(kinds) == set(MANOEUVRES) and min(kinds.values()) >= 11
    junctions = {r.name.split("-")[3] for r in routes}
    assert len(junctions) >= 10  # "many intersections"
    again = route_free_routes(town01, seed=0)
    assert [r.nodes for r in routes] == [r.nodes for r in again]
    assert [r.nodes for r in route_free_routes(town01, seed=1)] != [r.nodes for r in routes]


def test_manoeuvre_kinds_match_heading_change(town01):
    for m in junction_manoeuvres(town01)[:40]:
        yaw = town01.lanes.yaw
        change = np.rad2deg(np.angle(np.exp(1j * (yaw[m.exit] - yaw[m.entry]))))
        expected = "straight" if abs(change) < 30 else ("right" if change > 0 else "left")
        assert m.kind == expected
        assert all(town01.lanes.junction[list(m.nodes[1:-1])])


def test_collection_resumes_and_keeps_finished_episodes(town01, tmp_path):
    routes = route_free_routes(town01, seed=0, count=3)
    config = demonstration_config("Town01", 32, False, DATA)
    path = tmp_path / "free.zarr"
    collect_driving(path, routes[:2], config, max_steps=20, progress=False)
    first = EpisodeStore.open(path).episode(1)["action"].copy()
    store = collect_driving(path, routes, config, max_steps=20, progress=False)
    assert store.num_episodes == 3 and store.num_steps == 60
    np.testing.assert_array_equal(store.episode(1)["action"], first)
    # The route channel is omitted in route-free frames: no yellow pixel.
    frames = store.read("obs")
    assert not np.any(np.all(frames == (255, 255, 0), axis=-1))
    with pytest.raises(D2BCError, match="expected d2bc/BEVDriving-Town01-Route-v0"):
        collect_driving(path, routes, demonstration_config("Town01", 32, True, DATA), 20)


def test_training_route_is_the_documented_leaderboard_route(town01):
    route = training_route(town01, DATA)
    assert route.name == "leaderboard-7" and 1100 < route.length < 1250


# ---------------------------------------------------------------------- diversity
def test_diversity_metrics_on_hand_built_trajectories():
    line = np.stack([np.linspace(0, 50, 51), np.zeros(51)], 1)
    shifted = line + np.array([0.0, 3.0])
    assert mean_pairwise_distance([line, line]) == pytest.approx(0.0)
    assert mean_pairwise_distance([line, shifted]) == pytest.approx(3.0)
    # Over their common 10 m only; three paths give the mean of three pairs.
    short = line[:11] + np.array([0.0, 6.0])
    assert mean_pairwise_distance([line, shifted, short]) == pytest.approx((3 + 6 + 3) / 3)
    a, b = ((1, 2),), ((1, 3),)
    assert route_entropy([a, a, a]) == 0.0
    assert route_entropy([a, a, b, b]) == pytest.approx(1.0)
    assert route_entropy([a, b, (), ((0, 0),)]) == pytest.approx(2.0)


def test_decision_sequences_tell_junction_choices_apart(town01):
    by_entry: dict[int, list] = {}
    for m in junction_manoeuvres(town01):
        by_entry.setdefault(m.entry, []).append(m)
    options = next(ms for ms in by_entry.values() if len({m.kind for m in ms}) > 1)
    first, second = options[0], next(m for m in options if m.kind != options[0].kind)
    trajectories = []
    for m in (first, second, first):
        nodes = list(m.nodes)
        for _ in range(15):  # 15 m of approach and of exit lane
            nodes.insert(0, min(town01.graph.predecessors(nodes[0])))
            nodes.append(min(town01.graph.successors(nodes[-1])))
        trajectories.append(route_from_nodes(town01, nodes).xy)
    sequences = [decision_sequence(town01, t) for t in trajectories]
    assert len(sequences[0]) == 1 and sequences[0] == sequences[2] != sequences[1]
    d = diversity(town01, trajectories)
    assert d["distinct_sequences"] == 2
    assert d["route_entropy_bits"] == pytest.approx(0.918, abs=1e-3)
    assert d["mean_pairwise_distance_m"] > 0


# ---------------------------------------------------------------------- sweeps
def fake_rollouts(distances: list[float]) -> list[Rollout]:
    return [
        Rollout(d, 1.0, 0.0, "horizon", None, 10, np.zeros((11, 2), np.float32)) for d in distances
    ]


def test_top_checkpoints_rank_by_mean_then_earlier_epoch():
    rows = []
    for run, epoch, ds in [("a", 1, [1, 3]), ("a", 2, [5, 5]), ("b", 1, [4, 6]), ("b", 2, [0, 2]),
                           ("a", 3, [9, 0])]:  # fmt: skip
        rows += [{"method": "M", "run": run, "epoch": epoch, "distance_m": d} for d in ds]
    rows.append({"method": "N", "run": "c", "epoch": 4, "distance_m": 1.0})
    top = top_checkpoints(rows, k=3)
    assert top["M"] == [("b", 1), ("a", 2), ("a", 3)]  # means 5, 5 (earlier epoch first), 4.5
    assert top["N"] == [("c", 4)]


class FakeEvaluator:
    """Two rollouts per checkpoint (distances epoch and 2 x epoch); dies on call `die_at`."""

    def __init__(self, die_at: int | None = None, horizon: int = 10) -> None:
        self.calls: list[tuple[int, str]] = []
        self.die_at, self.horizon = die_at, horizon

    def settings(self, town: str) -> dict:
        return {"horizon": self.horizon}

    def __call__(self, ckpt, town):
        self.calls.append((ckpt.epoch, town))
        if len(self.calls) == self.die_at:
            raise KeyboardInterrupt
        return fake_rollouts([ckpt.epoch, 2 * ckpt.epoch]), {"horizon": self.horizon}


def fake_checkpoints(root: Path, epochs=(1, 2, 3)) -> list[Checkpoint]:
    """Checkpoint folders with a real policy config and stand-in weights (one per epoch)."""
    found = []
    policy = build_policy(tiny_policy_config("mse_bc"))
    for e in epochs:
        folder = root / "run" / f"epoch_{e:04d}"
        save_policy(policy, folder)
        (folder / "model.safetensors").write_bytes(f"weights {e}".encode())
        found.append(Checkpoint("M", "run", e, folder))
    return found


def test_interrupted_sweep_resumes_where_it_stopped(tmp_path):
    checkpoints = fake_checkpoints(tmp_path / "ckpts")
    log = RolloutLog(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        sweep(log, "sweep", checkpoints, ["Town01"], FakeEvaluator(die_at=3), progress=False)
    # A crash while writing a line: the torn line is dropped when the log is reopened.
    with open(tmp_path / "rollouts.jsonl", "a") as f:
        f.write('{"stage": "sweep", "run"')
    log = RolloutLog(tmp_path)
    assert len(log.rows) == 4
    evaluator = FakeEvaluator()
    sweep(log, "sweep", checkpoints, ["Town01"], evaluator, progress=False)
    assert evaluator.calls == [(3, "Town01")]
    reopened = RolloutLog(tmp_path)
    assert [(r["epoch"], r["distance_m"]) for r in reopened.rows] == [
        (1, 1), (1, 2), (2, 2), (2, 4), (3, 3), (3, 6)
    ]  # fmt: skip
    assert (tmp_path / "trajectories" / "run" / "sweep-Town01-epoch_0003.npz").is_file()


def test_a_checkpoint_cut_short_by_a_kill_is_evaluated_again(tmp_path):
    checkpoints = fake_checkpoints(tmp_path / "ckpts", (1, 2))
    sweep(RolloutLog(tmp_path), "sweep", checkpoints, ["Town01"], FakeEvaluator(), progress=False)
    lines = (tmp_path / "rollouts.jsonl").read_text().splitlines()
    # The kill came after the first of epoch 2's two lines (and tore the second).
    (tmp_path / "rollouts.jsonl").write_text("\n".join(lines[:3]) + "\n" + lines[3][:20])
    log = RolloutLog(tmp_path)
    assert [r["epoch"] for r in log.rows] == [1, 1]
    evaluator = FakeEvaluator()
    sweep(log, "sweep", checkpoints, ["Town01"], evaluator, progress=False)
    assert evaluator.calls == [(2, "Town01")]
    assert [r["epoch"] for r in RolloutLog(tmp_path).rows] == [1, 1, 2, 2]


def test_results_of_other_weights_or_settings_are_never_reused(tmp_path):
    checkpoints = fake_checkpoints(tmp_path / "ckpts", (1,))
    sweep(RolloutLog(tmp_path), "sweep", checkpoints, ["Town01"], FakeEvaluator(), progress=False)
    with pytest.raises(D2BCError, match="from other weights or evaluation settings"):
        sweep(RolloutLog(tmp_path), "sweep", checkpoints, ["Town01"], FakeEvaluator(horizon=20))
    # A different run in a folder of the same name: new weights, same key.
    (checkpoints[0].path / "model.safetensors").write_bytes(b"retrained")
    evaluator = FakeEvaluator()
    with pytest.raises(D2BCError, match="run epoch 1 in Town01"):
        sweep(RolloutLog(tmp_path), "sweep", checkpoints, ["Town01"], evaluator)
    assert evaluator.calls == []  # refused before any rollout


# ---------------------------------------------------------------------- end to end
def tiny_args(out: Path, preset: str) -> argparse.Namespace:
    return argparse.Namespace(out=str(out), preset=preset, seed=0, data_dir=DATA, no_progress=True)


def test_route_free_end_to_end_with_transfer(tmp_path, monkeypatch):
    tiny = driving.DrivingPreset(
        "carla-free/quick", trainings=1, horizon=30, rollouts=2, top_k=1, overlay_rollouts=3,
        demo_routes=2, episode_steps=25, multi_start=(2, 1),
        overrides=(*TINY, "policy.diffusion.num_steps=10"),  # DDIM-10 needs 10 steps
    )  # fmt: skip
    monkeypatch.setitem(FREE.presets, "tiny", tiny)
    out = tmp_path / "free"
    args = tiny_args(out, "tiny")
    args.inference_precision = "fp32"
    assert FREE.reproduce(args) == 0
    store = EpisodeStore.open(out / "data" / "train.zarr")
    assert store.num_episodes == 2 and store.spec.obs_shape == (48, 48, 3)
    rows = read_csv(out / "rollouts.csv")
    stages = Counter((r["group"], r["town"]) for r in rows)
    # 3 methods x 2 checkpoints x 2 rollouts in Town01; the top 1 per method in Town02; the
    # overlay rollouts at each method's Town01 peak and Town02 best; each method's best under
    # the authors' termination in both towns; each diffusion method's best with 3 samplers.
    assert stages == {("sweep", "Town01"): 12, ("transfer", "Town02"): 6,
                      ("overlay", "Town01"): 9, ("overlay", "Town02"): 9,
                      ("variant-authors", "Town01"): 6, ("variant-authors", "Town02"): 6,
                      ("sampler-ddpm", "Town01"): 4, ("sampler-ddim-10", "Town01"): 4,
                      ("multistart", "Town01"): 6, ("multistart", "Town02"): 6}  # fmt: skip
    assert {r["route"] for r in rows if r["group"] == "multistart"} == {"start-0", "start-1"}
    assert {r["termination"] for r in rows if r["group"] == "sweep"} == {"paper"}
    assert {r["termination"] for r in rows if r["group"] == "variant-authors"} == {"authors"}
    assert {r["sampler"] for r in rows if r["group"] == "sampler-ddim-10"} == {"ddim-10"}
    assert {r["sampler"] for r in rows if r["group"] == "sweep" and r["method"] != "MSE-BC"} == {
        "diffusion-x16"
    }
    selection = json.loads((out / "selection.json").read_text())
    transferred = {
        (r["method"], r["run"], int(r["epoch"])) for r in rows if r["group"] == "transfer"
    }
    assert transferred == {(m, run, e) for m, keys in selection.items() for run, e in keys}
    for method, [(_, epoch)] in selection.items():  # the Town01 peak was selected
        means = {}
        for r in rows:
            if r["group"] == "sweep" and r["method"] == method:
                means.setdefault(int(r["epoch"]), []).append(float(r["distance_m"]))
        assert max(means, key=lambda e: (np.mean(means[e]), -e)) == epoch
    for r in rows:
        assert 1 <= int(r["steps"]) <= 30 and float(r["distance_m"]) >= 0
        file, _, key = r["trajectory"].partition("#")
        assert np.load(out / file)[key].shape == (int(r["steps"]) + 1, 2)
    page = (out / "report.md").read_text()
    assert "Table 6" in page and "304.697" in page
    assert "Termination variant of the tables above: **paper**" in page
    assert "## The other termination variant" in page and "## Samplers" in page
    assert "## Several starts" in page and "## Collision at the roadside or at the kerb" in page
    assert "diffusion-x16 (the sweep)" in page  # the preset's own sampler, from the sweep rows
    for figure in ("dataset_routes", "distance_vs_epoch", "completion_vs_epoch", "top_town01",
                   "top_town02", "overlay_town01", "overlay_town02"):  # fmt: skip
        assert (out / "figures" / f"{figure}.png").is_file(), figure
    compute = json.loads((out / "compute.json").read_text())
    assert set(compute["methods"]) == {"MSE-BC", "Diffusion-BC", "Diffusion-2BC"}
    # timed as the rollouts ran: at the evaluation's --inference-precision, named on the page
    assert {m["inference_precision"] for m in compute["methods"].values()} == {"fp32"}
    assert "s (fp32) |" in page
    assert {"kerb_distance_m", "end_junction"} <= set(rows[0])
    assert all(float(r["kerb_distance_m"]) <= float(r["distance_m"]) + 1e-6 for r in rows)
    # Rerunning finds everything done: same rollouts, nothing retrained or re-evaluated.
    before = (out / "rollouts.jsonl").read_text()
    FREE.reproduce(args)
    assert (out / "rollouts.jsonl").read_text() == before
    # The dataset's junction coverage is written with it; the probe reads the runs.
    coverage = read_csv(out / "data" / "coverage.csv")
    assert len(coverage) == 36  # every approach listed; 25-step episodes cross no junction
    assert all(int(r["demos"]) == 0 for r in coverage)
    assert store.metadata["junction_coverage"]["approaches"] == 36
    assert store.metadata["junction_coverage"]["starts_in_junction"] == 0
    runs = sorted(str(p) for p in (out / "runs").iterdir())
    probe_args = ["--towns", "Town01", "--epochs", "2", "--samples", "4", "--preset", "tiny",
                  "--data-dir", DATA, "--no-progress"]  # fmt: skip
    assert main(["probe", "carla-free", *runs, "--out", str(tmp_path / "p1"), *probe_args]) == 0
    pooled = read_csv(tmp_path / "p1" / "probe_pooled.csv")
    methods = {"MSE-BC", "Diffusion-BC", "Diffusion-2BC"}
    assert {(r["method"], r["scope"]) for r in pooled} == {
        (m, s) for m in methods for s in ("all", "t_stems")
    }
    for r in pooled:
        shares = [float(r[c]) for c in ("left", "right", "straight", "averaging", "outside")]
        assert sum(shares) == pytest.approx(1.0, abs=1e-3)
        assert float(r["ci_low"]) <= float(r["commitment"]) <= float(r["ci_high"])
    assert (tmp_path / "p1" / "figures" / "probe_t_stems.png").is_file()
    assert "Junction probe" in (tmp_path / "p1" / "probe.md").read_text()
    main(["probe", "carla-free", *runs, "--out", str(tmp_path / "p2"), *probe_args])
    again = read_csv(tmp_path / "p2" / "probe_approaches.csv")
    assert again == read_csv(tmp_path / "p1" / "probe_approaches.csv")  # same seed, same shares
    # A probe killed part-way resumes from its finished pieces: one checkpoint's piece is gone
    # (as if killed before it was written), so only that one is measured again, to the same rows.
    pieces = sorted((tmp_path / "p2" / "parts").glob("*.json"))
    assert len(pieces) == 3  # one per (checkpoint, town)
    pieces[0].unlink()
    measured = []
    real_piece = driving.DrivingExperiment._probe_piece
    monkeypatch.setattr(driving.DrivingExperiment, "_probe_piece",
                        staticmethod(lambda *a: measured.append(a[1].run) or real_piece(*a)))  # fmt: skip
    assert main(["probe", "carla-free", *runs, "--out", str(tmp_path / "p2"), *probe_args]) == 0
    assert len(measured) == 1 and pieces[0].name.startswith(measured[0])
    assert read_csv(tmp_path / "p2" / "probe_approaches.csv") == again

    def untimed(rows):
        return [{k: v for k, v in r.items() if not k.endswith("_s") and k != "seconds"}
                for r in rows]  # fmt: skip

    assert untimed(read_csv(tmp_path / "p2" / "probe_pooled.csv")) == untimed(pooled)
    # Pieces from other settings are refused, not reused or overwritten.
    other = [a if a != "4" else "8" for a in probe_args]
    kept = pieces[1].read_bytes()
    assert main(["probe", "carla-free", *runs, "--out", str(tmp_path / "p2"), *other]) == 2
    assert pieces[1].read_bytes() == kept
    assert main(["probe", "carla-route", *runs, "--out", str(tmp_path / "p3"), *probe_args]) == 2
    # Closed loop: the several-start rollouts, watched; watching does not change them.
    closed = tmp_path / "c1"
    assert main(["probe", "carla-free", *runs, "--closed-loop", "--out", str(closed),
                 *probe_args[:2], *probe_args[4:]]) == 0  # fmt: skip
    multi = [r for r in rows if r["group"] == "multistart" and r["town"] == "Town01"]
    watched = read_csv(closed / "closed_loop_pooled.csv")
    assert {(r["method"], int(r["epoch"])) for r in watched} == {(m, e) for m in methods
                                                                 for e in (1, 2)}  # fmt: skip
    matched = 0
    for r in watched:
        same = [float(m["distance_m"]) for m in multi
                if (m["run"], m["epoch"]) == (r["run"], r["epoch"])]  # fmt: skip
        if same:
            matched += 1
            assert float(r["mean_distance_m"]) == pytest.approx(np.mean(same), abs=0.06)
    assert matched >= 3 * 2  # each method's best checkpoint, both scopes
    assert "Closed-loop junction probe" in (closed / "closed_loop.md").read_text()
    # Resumed from its pieces, one of them measured again: the same table.
    (closed / "parts" / sorted(p.name for p in (closed / "parts").iterdir())[-1]).unlink()
    assert main(["probe", "carla-free", *runs, "--closed-loop", "--out", str(closed),
                 *probe_args[:2], *probe_args[4:]]) == 0  # fmt: skip
    assert untimed(read_csv(closed / "closed_loop_pooled.csv")) == untimed(watched)
    # A run that has not finished is refused before any rollout, nothing written.
    unfinished = tmp_path / "unfinished"
    shutil.copytree(runs[0], unfinished)
    shutil.rmtree(unfinished / "policy")
    evaluate = ["evaluate", "carla-free", str(unfinished), "--preset", "tiny", "--data-dir", DATA,
                "--out", str(tmp_path / "e"), "--no-progress"]  # fmt: skip
    assert main(evaluate) == 2
    assert not (tmp_path / "e").exists()


def test_a_preset_whose_schedule_cannot_run_a_compared_sampler_is_refused():
    with pytest.raises(D2BCError, match="samplers: ddim-10 cannot run on this preset"):
        driving.DrivingPreset("carla-free/quick", trainings=1, overrides=TINY)


def test_the_ablation_presets_are_parts_of_one_ablation():
    """Each route-free variants preset trains valid configurations, and differs from the full
    ablation only in its variants, so `d2bc seeds` and a shared folder take them as parts."""
    full = FREE.presets["quick-ablation"]
    names = {}
    for preset in ("quick-ablation", "quick-ablation-core", "quick-flow"):
        exp = FREE.presets[preset]
        assert replace(exp, variants=full.variants) == full
        plan = exp.plan(Path("store.zarr"), 0)  # validates every configuration
        names[preset] = {t.label: FREE.table_names(exp)(t.config) for t in plan}
    assert names["quick-flow"] == {"flow-bc #0": "Flow-BC", "flow-2bc #0": "Flow-2BC"}
    assert set(names["quick-ablation-core"].values()) == {
        "Diffusion-BC", "Diffusion-2BC", "Diffusion-2BC (fixed 0.3)"
    }  # fmt: skip
    assert len(set(names["quick-ablation"].values())) == len(full.variants)  # all apart
    assert names["quick-ablation"]["diffusion-2bc-per-step #0"] == (
        "Diffusion-2BC (exponential per step)"
    )
    # The palette preset is the decisive cells in the authors' grey levels, nothing else.
    palette = FREE.presets["quick-authors-palette"]
    assert palette.bev_palette == "authors"
    assert replace(palette, bev_palette="paper") == FREE.presets["quick-ablation-core"]


def test_no_two_seeds_of_a_preset_train_the_same_model():
    """Model k of seed s trains with seed s * trainings + k: the route-conditioned data does not
    depend on the seed, so `seed + k` made seed 1's model 0 seed 0's model 1. Seed 0 and every
    one-training preset keep the seeds they always had."""

    def seeds(exp, seed):
        return [(t.run, t.config.train.seed) for t in exp.plan(Path("store.zarr"), seed)]

    route = ROUTE.presets["quick"]  # two trainings, the registered methods
    ablation = replace(FREE.presets["quick-ablation-core"], trainings=2)  # two, variants
    for exp in (route, ablation):
        plans = {seed: seeds(exp, seed) for seed in range(3)}
        assert {s for _, s in plans[0]} == {0, 1}
        assert {s for _, s in plans[1]} == {2, 3}
        assert {s for _, s in plans[2]} == {4, 5}
        for seed, plan in plans.items():  # run -k ends every slug, and fixes its seed
            assert all(s == seed * 2 + int(run.rsplit("-", 1)[1]) for run, s in plan)
    one = FREE.presets["quick"]
    assert {s for _, s in seeds(one, 3)} == {3}
    with pytest.raises(ValueError, match=r"model index 2 is outside 0\.\.1"):
        training_seed(0, 2, 2)


def test_the_authors_palette_runs_from_collection_to_rollouts(tmp_path, monkeypatch):
    """`bev_palette = "authors"`: the store is rendered in the authors' grey levels and named
    apart, and its policy is driven in the palette it was trained on."""
    tiny = driving.DrivingPreset(
        "carla-free/quick", trainings=1, horizon=15, rollouts=1, top_k=1, overlay_rollouts=0,
        demo_routes=2, episode_steps=20, overrides=(*TINY, "train.epochs=1"),
        terminations=("paper",), samplers=False, variants=(("mse-bc", "mse_bc", ()),),
        multi_start=None, bev_palette="authors",
    )  # fmt: skip
    monkeypatch.setitem(FREE.presets, "tiny-authors", tiny)
    driven = []  # the palette of every rollout's BEV

    def bev(palette="paper"):
        driven.append(palette)
        return BEVConfig(palette=palette)

    monkeypatch.setattr(driving, "BEVConfig", bev)
    out = tmp_path / "authors"
    assert FREE.reproduce(tiny_args(out, "tiny-authors")) == 0
    assert driven and set(driven) == {"authors"}
    store = EpisodeStore.open(out / "data" / "train.zarr")
    assert store.spec.env_id == "d2bc/BEVDriving-Town01-RouteFree-authors-v0"
    greys = {tuple(c) for c in store.read("obs").reshape(-1, 3)}
    assert {(76, 76, 76), (105, 105, 105)} <= greys <= {(g, g, g) for g in (0, 76, 89, 105, 226)}
    rows = read_csv(out / "rollouts.csv")
    assert {r["town"] for r in rows} == {"Town01", "Town02"} and rows  # driven in both towns
    assert json.loads((out / "experiment.json").read_text())["settings"]["bev_palette"] == "authors"


def count_several_start_drives(monkeypatch) -> list[tuple[str, str]]:
    """The (run, town) of every several-start evaluation from here on, as they are driven."""
    drives, real = [], driving._Evaluator.__call__

    def counted(self, ckpt, town, watch=None):
        if self.starts is not None:
            drives.append((ckpt.run, town))
        return real(self, ckpt, town, watch)

    monkeypatch.setattr(driving._Evaluator, "__call__", counted)
    return drives


def untimed_piece(path: Path) -> dict:
    """A closed-loop piece without its wall-clock times."""
    piece = json.loads(path.read_text())
    for row in piece["payload"]["pooled_rows"]:
        row.pop("rollout_s"), row.pop("probe_s")
    return piece


def test_route_free_variants_are_trained_named_apart_and_probed(tmp_path, monkeypatch, capsys):
    """The ablation's machinery at test size: variants of one method train side by side, keep
    their own names in every table and are probed in the evaluate stage."""
    variants = (
        ("diffusion-2bc", "diffusion_2bc", ()),
        ("diffusion-2bc-cosine", "diffusion_2bc", ("train.alpha.name=cosine",)),
        ("diffusion-bc-ema", "diffusion_bc", ("train.ema_decay=0.9",)),
        ("flow-2bc", "flow_2bc", ("policy.flow.steps=2",)),  # a flow policy, probed too
    )
    tiny = driving.DrivingPreset(
        "carla-free/quick", trainings=1, horizon=15, rollouts=1, top_k=1, overlay_rollouts=0,
        demo_routes=2, episode_steps=20, overrides=(*TINY, "train.epochs=1"),
        terminations=("paper",), samplers=False, variants=variants, probe=True, probe_samples=2,
        multi_start=(1, 1), closed_loop_probe=True,
    )  # fmt: skip
    monkeypatch.setitem(FREE.presets, "tiny-variants", tiny)
    out = tmp_path / "variants"
    # A preset with fewer variants first (as quick-ablation-core before quick-ablation): the
    # full preset into the same folder keeps its run, rollouts and probe pieces as they are.
    monkeypatch.setitem(FREE.presets, "tiny-core", replace(tiny, variants=variants[:1]))
    assert FREE.reproduce(tiny_args(out, "tiny-core")) == 0
    core = out / "runs" / "diffusion-2bc-0"
    files = [*core.rglob("*.safetensors"), *out.glob("*/parts/*.json")]
    kept = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in files}
    assert {p.parent.parent.name for p in kept if p.suffix == ".json"} == {"probe", "closed-loop"}
    core_rows = read_csv(out / "rollouts.csv")
    several = count_several_start_drives(monkeypatch)
    assert FREE.reproduce(tiny_args(out, "tiny-variants")) == 0
    # Each new variant's several starts were driven once per town, watched as they went: the
    # closed-loop probe did not drive them again.
    assert Counter(several) == {(r, t): 1 for r in ("diffusion-2bc-cosine-0", "diffusion-bc-ema-0",
                                                    "flow-2bc-0") for t in ("Town01", "Town02")}  # fmt: skip
    assert all((p.read_bytes(), p.stat().st_mtime_ns) == was for p, was in kept.items())
    assert [r for r in read_csv(out / "rollouts.csv") if r["run"] == core.name] == core_rows
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "diffusion-2bc-0", "diffusion-2bc-cosine-0", "diffusion-bc-ema-0", "flow-2bc-0"
    ]  # fmt: skip
    names = {"Diffusion-2BC", "Diffusion-2BC (cosine)", "Diffusion-BC (EMA 0.9)", "Flow-2BC"}
    rows = read_csv(out / "rollouts.csv")
    assert {r["method"] for r in rows} == names
    assert "overlay" not in {r["group"] for r in rows}  # overlay_rollouts=0: no Fig. 6
    assert (out / "runs" / "diffusion-bc-ema-0" / "policy" / "ema.safetensors").is_file()
    pooled = read_csv(out / "probe" / "probe_pooled.csv")
    assert {r["method"] for r in pooled} == names
    # each approach with its run's training coverage, in the town the runs were trained in
    approaches = read_csv(out / "probe" / "probe_approaches.csv")
    assert {r["town"] == "Town01" for r in approaches} == {True, False}
    assert all((r["demos_left"] != "") == (r["town"] == "Town01") for r in approaches)
    assert {r["town"] for r in pooled} == {"Town01", "Town02"}
    # the closed-loop probe watched each variant's several-start rollouts, in both towns
    watched = read_csv(out / "closed-loop" / "closed_loop_pooled.csv")
    assert {(r["method"], r["town"]) for r in watched} == {(n, t) for n in names
                                                            for t in ("Town01", "Town02")}  # fmt: skip
    multi = {(r["run"], r["epoch"], r["town"]): float(r["distance_m"]) for r in rows
             if r["group"] == "multistart"}  # fmt: skip
    for r in watched:  # one start, one rollout: the same rollout, watched
        assert float(r["mean_distance_m"]) == pytest.approx(
            multi[(r["run"], r["epoch"], r["town"])], abs=0.06
        )
    # Those pieces are the ones the probe measures on rollouts of its own: without them, the
    # stage drives every several start again (the rows are done), to the same pieces.
    parts = out / "closed-loop" / "parts"
    fused = {p.name: untimed_piece(p) for p in parts.glob("*.json")}
    assert len(fused) == 4 * 2
    shutil.rmtree(out / "closed-loop")
    several.clear()
    assert FREE.reproduce(tiny_args(out, "tiny-variants")) == 0
    assert len(several) == 4 * 2
    assert {p.name: untimed_piece(p) for p in parts.glob("*.json")} == fused
    # ... and the rows are those of the several starts driven unwatched.
    [ckpt] = [c for c in driving.select_checkpoints([core], None, FREE.table_names(tiny))
              if c.epoch == 1]  # fmt: skip
    unwatched, _ = driving._Evaluator(FREE, tiny, 0, DATA, False, starts=(1, 1))(ckpt, "Town02")
    assert [round(r.distance, 3) for r in unwatched] == [
        float(r["distance_m"]) for r in rows
        if (r["group"], r["run"], r["town"]) == ("multistart", core.name, "Town02")]  # fmt: skip
    page = (out / "report.md").read_text()
    assert all(name in page for name in names)
    # `d2bc seeds` compares the several-start distance and the probes' numbers at the peak.
    found = {(h.row, h.metric): h.value for h in FREE.headline(out)}
    # ... also from the folder without its weights and store (results kept, or shared, alone)
    light = tmp_path / "light"
    shutil.copytree(out, light, ignore=shutil.ignore_patterns("*.safetensors", "*.zarr"))
    assert not list(light.rglob("*.safetensors"))
    assert {(h.row, h.metric): h.value for h in FREE.headline(light)} == pytest.approx(found)
    selection = json.loads((out / "selection.json").read_text())
    for name in names:
        assert found[(name, "Town01, several starts (m)")] == pytest.approx(np.mean(
            [float(r["distance_m"]) for r in rows
             if (r["group"], r["method"], r["town"]) == ("multistart", name, "Town01")]))  # fmt: skip
        [(run, epoch)] = selection[name]
        [stem] = [r for r in pooled if (r["method"], r["run"], int(r["epoch"]), r["town"],
                  r["frame_set"], r["scope"]) == (name, run, epoch, "Town01", "ambiguous",
                  "t_stems")]  # fmt: skip
        assert found[(name, "Town01, T-stem commitment (open loop)")] == pytest.approx(
            float(stem["commitment"]), nan_ok=True
        )
        assert found[(name, "Town01, T-stem coverage (open loop)")] == pytest.approx(
            float(stem["coverage"]), nan_ok=True
        )
        # the peak run's last training epoch, its diffusion or flow loss as the run logged it
        last = json.loads((out / "runs" / run / "metrics.jsonl").read_text().splitlines()[-1])
        term = "fm" if name == "Flow-2BC" else "dbc"
        assert found[(name, "generative loss, last training epoch")] == last[term]
    # the report's Training section: each run's loss terms and the figure of them
    assert "## Training" in page and (out / "figures" / "training.png").is_file()
    assert all(f"| {name} | {run} | 1 |" in page for name, [(run, _)] in selection.items())
    # Seed 1 of the smaller preset beside seed 0 of the full one, and a second part of seed 1
    # (`--variants`) in its own folder: `d2bc seeds` combines the variants two seeds ran and
    # keeps the other with its one seed.
    seed1, part = tmp_path / "core-s1", tmp_path / "ema-s1"
    assert FREE.reproduce(argparse.Namespace(**{**vars(tiny_args(seed1, "tiny-core")),
                                                "seed": 1})) == 0  # fmt: skip
    common = ["--preset", "tiny-variants", "--seed", "1", "--data-dir", DATA, "--no-progress"]
    bad = [(["diffusion-bc"], "--variants 'diffusion-bc': not a variant of preset 'tiny-variants'"),
           (["diffusion-bc-ema", "diffusion-bc-ema"], "--variants 'diffusion-bc-ema': twice")]  # fmt: skip
    for names, message in bad:  # refused before any work: nothing written
        assert main(["reproduce", "carla-free", *common, "--out", str(part),
                     "--variants", *names]) == 2  # fmt: skip
        assert message in capsys.readouterr().err and not part.exists()
    assert main(["reproduce", "carla-free", *common, "--out", str(part),
                 "--variants", "diffusion-bc-ema"]) == 0  # fmt: skip
    assert [v[0] for v in json.loads((part / "experiment.json").read_text())["settings"][
        "variants"]] == ["diffusion-bc-ema"]  # fmt: skip
    assert sorted(p.name for p in (part / "runs").iterdir()) == ["diffusion-bc-ema-0"]
    both = tmp_path / "both"
    assert main(["seeds", "carla-free", str(out), str(seed1), str(part), "--out", str(both)]) == 0
    per_row = Counter(r["row"] for r in read_csv(both / "seeds.csv")
                      if r["metric"] == "Town01 peak distance (m)")  # fmt: skip
    assert per_row == {"Diffusion-2BC": 2, "Diffusion-2BC (cosine)": 1,
                       "Diffusion-BC (EMA 0.9)": 2, "Flow-2BC": 1}  # fmt: skip
    assert "variants per folder" in (both / "seeds.md").read_text()
    data = Counter(r["seed"] for r in read_csv(both / "seeds.csv")
                   if r["metric"] == "T-stems shown both ways")  # fmt: skip
    assert data == {"0": 1, "1": 1}  # each seed's data once, though seed 1 came in two parts
    assert "2 seeds" in (both / "seeds.md").read_text().splitlines()[0]
    with pytest.raises(D2BCError, match="closed_loop_probe: watches the several-start"):
        driving.DrivingPreset("carla-free/quick", trainings=1, closed_loop_probe=True,
                              samplers=False)  # fmt: skip
    with pytest.raises(D2BCError, match="overlay_rollouts -1: expected rollouts"):
        driving.DrivingPreset("carla-free/quick", trainings=1, overlay_rollouts=-1)
    with pytest.raises(D2BCError, match=r"closed_loop_after_m -1\.0: expected a distance"):
        driving.DrivingPreset("carla-free/quick", trainings=1, closed_loop_after_m=-1.0)


def tiny_route_preset(horizon: int = 20, episode_steps: int = 40) -> driving.DrivingPreset:
    """carla-route at test size: one 1-epoch model per method, 2 routes, the paper variant."""
    return driving.DrivingPreset(
        "carla-route/quick", trainings=1, horizon=horizon, rollouts=2, episode_steps=episode_steps,
        overrides=(*TINY, "train.epochs=1"), terminations=("paper",), samplers=False,
    )  # fmt: skip


def test_route_conditioned_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setitem(ROUTE.presets, "tiny", tiny_route_preset())
    out = tmp_path / "route"
    assert ROUTE.reproduce(tiny_args(out, "tiny")) == 0
    frames = EpisodeStore.open(out / "data" / "train.zarr").read("obs")
    assert frames.shape == (40, 48, 48, 3)
    assert np.any(np.all(frames == (255, 255, 0), axis=-1))  # the route is drawn
    rows = read_csv(out / "rollouts.csv")
    assert len(rows) == 3 * 2 and {r["group"] for r in rows} == {"sweep"}
    assert {r["route"] for r in rows} == {"eval-0", "eval-1"}
    assert "Table 5" in (out / "report.md").read_text()
    # The same runs at another inference precision: refused in this folder (its results are
    # of the saved precision), evaluated into a new one, each row saying which it ran at.
    saved = rows[0]["inference_precision"]
    assert saved == precision_name("auto", torch.device("cpu"))
    other = "fp32" if saved == "bf16" else "bf16"
    runs = [str(p) for p in sorted((out / "runs").iterdir())]
    args = ["evaluate", "carla-route", *runs, "--preset", "tiny", "--data-dir", DATA,
            "--inference-precision", other, "--no-progress"]  # fmt: skip
    assert main([*args, "--out", str(out)]) == 2
    assert main([*args, "--video", "1", "--out", str(tmp_path / "other")]) == 0
    again = read_csv(tmp_path / "other" / "rollouts.csv")
    assert len(again) == 6 and {r["inference_precision"] for r in again} == {other}
    # --video 1: the first rollout of each checkpoint filmed, every step it drove, and the
    # rollouts the same as unfilmed ones (the distances of the saved-precision folder's rows
    # are another precision's, so compare the filmed folder with itself by steps)
    import imageio_ffmpeg

    videos = sorted((tmp_path / "other" / "videos").iterdir())
    assert len(videos) == 3 and all(v.suffix == ".mp4" for v in videos)
    first = {r["run"]: r for r in again if r["route"] == "eval-0"}
    for video in videos:
        run = video.name.split("-epoch_")[0]
        reader = imageio_ffmpeg.read_frames(str(video))
        meta = next(reader)
        assert min(meta["size"]) >= 384  # watchable, whatever the policy's resolution
        assert sum(1 for _ in reader) == int(first[run]["steps"])
    assert main(["evaluate", "claw", runs[0], "--video", "1", "--out", str(tmp_path / "c")]) == 2


def test_route_conditioned_seeds_give_table_5_per_seed(tmp_path, monkeypatch):
    from d2bc.experiments.carla_route import EXPERIMENT as ROUTE
    from d2bc.report.driving import route_best

    monkeypatch.setitem(ROUTE.presets, "tiny", tiny_route_preset(horizon=15, episode_steps=30))
    folders = [tmp_path / "s0", tmp_path / "s1"]
    for seed, folder in enumerate(folders):
        args = argparse.Namespace(out=str(folder), preset="tiny", seed=seed, data_dir=DATA,
                                  no_progress=True)  # fmt: skip
        assert ROUTE.reproduce(args) == 0
    out = tmp_path / "both"
    assert main(["seeds", "carla-route", *map(str, folders), "--out", str(out)]) == 0
    page = (out / "seeds.md").read_text()
    for method in ("MSE-BC", "Diffusion-BC", "Diffusion-2BC"):
        distances = []
        for folder in folders:
            sweep = [r for r in read_csv(folder / "rollouts.csv") if r["group"] == "sweep"]
            best, by_epoch = route_best(sweep)[method]
            distances.append(np.mean([float(r["distance_m"]) for r in by_epoch[best]]))
        row = table_row(page, method, "Table 5 distance (m)")
        assert row[2:6] == [f"{distances[0]:.3f}", f"{distances[1]:.3f}", "2",
                            f"{np.mean(distances):.3f}"]  # fmt: skip
    assert "1430.05 ± 580.55" in page  # the paper's MSE-BC distance beside ours
    # Rows written before the precision column existed ran at their checkpoint's saved one.
    log = folders[0] / "rollouts.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    ran_at = {r.pop("inference_precision") for r in rows}
    assert len(ran_at) == 1 and ran_at <= {"fp32", "bf16"}
    log.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert {h.precision for h in ROUTE.headline(folders[0])} == ran_at


def test_the_study_pilot_runs_a_method_per_sitting_as_its_whole_would(tmp_path, monkeypatch):
    """Q3's pilot in parts (`--variants`, one method per folder) trains what the registered
    methods train and drives the same rollouts as one folder of all of them; `d2bc study` reads
    the one seed's parts as its whole, each method's completion beside the paper's."""
    from d2bc.experiments.carla_route import PRESETS
    from d2bc.experiments.common import method_trainings, method_variants
    from d2bc.report.study import write_study

    pilot = PRESETS["study-pilot"]
    parts = {t.run: t.config.to_dict() for t in pilot.plan(tmp_path / "s.zarr", 10)}
    whole = {t.run: t.config.to_dict()
             for t in method_trainings(pilot.run_config, tmp_path / "s.zarr", 1, 10)}  # fmt: skip
    assert parts == whole and len(parts) == 3
    assert all(c["train"]["epochs"] == 300 and c["train"]["seed"] == 10 for c in parts.values())
    tiny = replace(tiny_route_preset(horizon=15, episode_steps=30), variants=method_variants()[:2])
    monkeypatch.setitem(ROUTE.presets, "tiny-pilot", tiny)
    assert ROUTE.reproduce(tiny_args(tmp_path / "whole", "tiny-pilot")) == 0
    folders = []
    for slug in ("mse-bc", "diffusion-bc"):
        folders.append(tmp_path / f"study-q3-s0-{slug}")
        args = tiny_args(folders[-1], "tiny-pilot")
        args.variants = [slug]
        assert ROUTE.reproduce(args) == 0

    def driven(folder):
        return sorted((r["run"], r["route"], r["distance_m"], r["completion"], r["steps"])
                      for r in read_csv(folder / "rollouts.csv"))  # fmt: skip

    assert driven(tmp_path / "whole") == sorted(driven(folders[0]) + driven(folders[1]))
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"alpha": 0.05, "bootstrap": 100, "questions": [{
        "id": "Q3", "experiment": "carla-route", "preset": "tiny-pilot", "seeds": [0],
        "metric": "Table 5 completion", "better": "higher",
        "describe": ["MSE-BC", "Diffusion-BC"]}]}))  # fmt: skip
    page = write_study(plan, folders, tmp_path / "study", lambda _: ROUTE).read_text()
    assert "## Q3: carla-route --preset tiny-pilot (descriptive: no test)" in page
    whole_values = {h.row: h.value for h in ROUTE.headline(tmp_path / "whole")
                    if h.metric == "Table 5 completion"}  # fmt: skip
    row = table_row(page, "0")
    assert row[1:3] == [f"{whole_values['MSE-BC']:.3f}", f"{whole_values['Diffusion-BC']:.3f}"]
    assert table_row(page, "the paper")[1:3] == ["0.83 ± 0.26", "1.00 ± 0.00"]
    assert "verdict" not in page and "Seeds in: 0 (registered: 0)" in page
    assert "Finished: every registered method and seed is in." in page
    one = write_study(plan, folders[1:], tmp_path / "one", lambda _: ROUTE).read_text()
    assert "**Not finished**: no value yet for MSE-BC (seed 0)." in one


@pytest.fixture(scope="module")
def tiny_free_runs(tmp_path_factory):
    """An MSE-BC, a Diffusion-BC and a Flow-BC run of one tiny epoch on two route-free
    demonstrations."""
    from d2bc.experiments.protocol import Context

    tiny = driving.DrivingPreset(
        "carla-free/quick", trainings=1, demo_routes=2, episode_steps=20,
        overrides=(*TINY, "train.epochs=1"), terminations=("paper",), samplers=False,
        variants=(("mse-bc", "mse_bc", ()), ("diffusion-bc", "diffusion_bc", ()),
                  ("flow-bc", "flow_bc", ("policy.flow.steps=2",))),
    )  # fmt: skip
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(FREE.presets, "tiny-guide", tiny)
        ctx = Context.of(tiny_args(tmp_path_factory.mktemp("free"), "tiny-guide"))
        return [str(r) for r in FREE.train_stage(ctx, tiny, FREE.collect_stage(ctx, tiny))]


def test_guide_drives_route_free_checkpoints_on_the_route_protocols_routes(
    tiny_free_runs, tmp_path, monkeypatch, capsys
):
    """`d2bc guide`: each checkpoint on the carla-route preset's routes (not drawn), unguided
    and guided; MSE-BC, one action per observation, drives the same either way."""
    monkeypatch.setitem(ROUTE.presets, "tiny", tiny_route_preset(horizon=25))
    out = tmp_path / "guided"
    command = ["guide", "carla-free", *tiny_free_runs, "--route-preset", "tiny", "--samples",
               "4", "--data-dir", DATA, "--no-progress"]  # fmt: skip
    assert main([*command, "--out", str(out)]) == 0
    rows = read_csv(out / "rollouts.csv")
    for r in rows:  # named by what they change from the quick preset: "MSE-BC (1 epochs)"
        r["method"] = r["method"].split(" (")[0]
    assert Counter((r["group"], r["method"]) for r in rows) == {
        (group, method): 2 for group in ("unguided", "guided")
        for method in ("MSE-BC", "Diffusion-BC", "Flow-BC")
    }  # fmt: skip
    assert {r["route"] for r in rows} == {"eval-0", "eval-1"}
    mse = {g: [r["distance_m"] for r in rows if r["method"] == "MSE-BC" and r["group"] == g]
           for g in ("unguided", "guided")}  # fmt: skip
    assert mse["unguided"] == mse["guided"]
    assert "# Command-guided mode selection" in (out / "guided.md").read_text()
    assert (out / "figures" / "guided.png").is_file()
    # Watched again at every junction: the rollouts recorded are found done, the watched
    # ones are the same guided rollouts.
    assert main([*command, "--out", str(out), "--closed-loop"]) == 0
    watched = read_csv(out / "closed-loop" / "closed_loop_pooled.csv")
    for r in watched:
        guided = [float(g["distance_m"]) for g in rows
                  if g["group"] == "guided" and g["run"] == r["run"]]  # fmt: skip
        assert float(r["mean_distance_m"]) == pytest.approx(np.mean(guided), abs=0.06)
    assert len(watched) == 3 * 2  # three checkpoints, two scopes
    # The rank rule is part of what the guided rows record: the other rule is refused here.
    capsys.readouterr()
    assert main([*command, "--out", str(out), "--ranks", "half-even"]) == 2
    assert "guidance" in capsys.readouterr().err
    capsys.readouterr()
    assert main(["guide", "carla-route", *tiny_free_runs, "--out", str(tmp_path / "x"),
                 "--data-dir", DATA]) == 2  # fmt: skip
    assert "guide drives route-free policies (carla-free)" in capsys.readouterr().err


def test_closed_loop_passes_carry_their_runs_training_coverage(tiny_free_runs, tmp_path):
    """Each watched pass gets how its run's demonstrations took that approach's exits (the
    store's data/coverage.csv), in the town the run was trained in; blank elsewhere, and
    where the run's store is gone."""
    run = Path(tiny_free_runs[1])
    coverage = read_csv(run.parent.parent / "data" / "coverage.csv")
    epoch, path = RunDir(run).checkpoints()[-1]
    ckpt = Checkpoint("Diffusion-BC", run.name, epoch, path)
    who = {"method": "Diffusion-BC", "run": run.name, "epoch": epoch}
    passes = [{**who, "town": town, "approach": c["approach"]}
              for town in ("Town01", "Town02") for c in coverage]  # fmt: skip
    joined = driving.with_training_coverage(passes, [ckpt], DATA)
    for p, c in zip(joined[: len(coverage)], coverage, strict=True):  # counts, not blanks
        assert [str(p[k]) for k in driving.DEMOS] == [c[k] for k in driving.DEMOS] != [""] * 3
    assert all(p[k] == "" for p in joined[len(coverage) :] for k in driving.DEMOS)  # Town02
    moved = tmp_path / run.name
    shutil.copytree(run, moved)
    manifest = json.loads((moved / "config.json").read_text())
    manifest["data"]["store"] = str(tmp_path / "gone.zarr")
    (moved / "config.json").write_text(json.dumps(manifest))
    gone = Checkpoint("Diffusion-BC", run.name, epoch, moved / "checkpoints" / path.name)
    assert all(p[k] == "" for p in driving.with_training_coverage(passes, [gone], DATA)
               for k in driving.DEMOS)  # fmt: skip


def test_sample_sweep_probes_driving_commitment_under_each_sampler(tiny_free_runs, tmp_path):
    out = tmp_path / "sweep"
    assert main(["sample-sweep", "carla-free", *tiny_free_runs, "--out", str(out), "--samplers",
                 "ddpm", "ddim-2", "euler-2", "--samples", "2", "--repeats", "1", "--data-dir",
                 DATA, "--no-progress"]) == 0  # fmt: skip
    rows = read_csv(out / "sample_sweep.csv")
    assert [(r["method"], r["sampler"]) for r in rows] == [
        ("MSE-BC", "(deterministic)"), ("Diffusion-BC", "ddpm"), ("Diffusion-BC", "ddim-2"),
        ("Flow-BC", "euler-2"),
    ]  # fmt: skip
    for row in rows:
        for scope in ("Town01_t_stems_ambiguous", "Town01_all_decisive"):
            assert 0.0 <= float(row[scope]) <= 1.0
    assert "commitment against latency" in (out / "sample_sweep.md").read_text()


def test_junction_headlines_read_the_peak_checkpoints_t_stem_passes(tmp_path):
    from d2bc.report.driving import junction_headlines
    from d2bc.report.tables import write_csv

    who = {"method": "Diffusion-2BC", "run": "diffusion-2bc-0", "epoch": 8, "town": "Town01"}
    passes = [{**who, "t_stem": True, "outcome": o, "executed_between": b}
              for o, b in (("left", 0.0), ("lost", 1.0), ("lost", 0.5), ("right", 0.1))]  # fmt: skip
    passes += [{**who, "t_stem": False, "outcome": "straight", "executed_between": 0.0},
               {**who, "epoch": 6, "t_stem": True, "outcome": "left", "executed_between": 0.0}]  # fmt: skip
    (tmp_path / "closed-loop").mkdir()
    write_csv(tmp_path / "closed-loop" / "closed_loop_passes.csv", passes)
    found = {h.metric: h.value for h in junction_headlines(tmp_path, "Diffusion-2BC",
                                                           ("diffusion-2bc-0", 8))}  # fmt: skip
    assert found == {"T-stem passes (closed loop)": 4.0,
                     "T-stem passes left (closed loop share)": 0.25,
                     "T-stem passes right (closed loop share)": 0.25,
                     "T-stem passes lost (closed loop share)": 0.5,
                     "T-stem steering between exits (closed loop share)": pytest.approx(0.4)}  # fmt: skip
    assert junction_headlines(tmp_path, "MSE-BC", ("mse-bc-0", 8)) == []
