"""The paper's CARLA BEV experiments (Sec. 5.3-5.5, Tables 5 and 6): collect -> train -> sweep ->
report, shared by the route-conditioned (`carla_route`) and route-free (`carla_free`) modules.

DIR/data/train.zarr                  expert demonstrations (RGB BEV frames, actions, pose, speed)
DIR/data/coverage.csv                per junction approach, how many demonstrations took each exit
DIR/runs/<method>-<k>/               training run k of each method (all checkpoints kept)
DIR/rollouts.jsonl, rollouts.csv     one row per rollout: group, method, run, epoch, town, ...
DIR/trajectories/<run>/*.npz         the trajectory of every rollout
DIR/checkpoints.csv                  per checkpoint and town: distance/completion stats, diversity
DIR/selection.json                   route-free: the top-k Town01 checkpoints sent to Town02
DIR/rollouts.jsonl groups            sweep (every checkpoint, Town01), transfer (Town02), overlay
                                     (Fig. 6), variant-<termination> (the selected checkpoints
                                     under the other termination variant), sampler-<name> (each
                                     method's best checkpoint with DDPM, Diffusion-X 16, DDIM-10)
DIR/compute.json                     train s / 10 epochs, inference s / 100 steps, precision, hardware
DIR/report.md, DIR/figures/          the tables beside the paper's and all figures
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from d2bc.config import DataConfig, RunConfig, TrainConfig
from d2bc.data.store import EpisodeStore
from d2bc.envs.driving.bev import PALETTES, BEVConfig
from d2bc.envs.driving.demonstrations import (
    DESIGN,
    ROUTE_FREE_COUNT,
    ROUTE_STEPS,
    TRAINING_ROUTE,
    Recovery,
    collect_driving,
    demonstration_config,
    lane_offsets,
    offset_rows,
    route_free_routes,
    store_coverage,
    store_town,
    training_route,
)
from d2bc.envs.driving.env import (
    TESTBEDS,
    DrivingConfig,
    env_id,
    load_town,
    palette_of,
    testbed_label,
)
from d2bc.envs.driving.infractions import COLLISION_LINES, TERMINATIONS
from d2bc.envs.driving.junctions import CLEAR_M
from d2bc.envs.driving.routes import Route, leaderboard_routes, random_route
from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError
from d2bc.evaluate import closed_loop
from d2bc.evaluate.closed_loop import WINDOW_AFTER_M, JunctionRecorder
from d2bc.evaluate.commands import Guidance, command_labeller
from d2bc.evaluate.executors import LocalExecutor, make_executor
from d2bc.evaluate.parts import Parts, piece_key
from d2bc.evaluate.probe import (
    CATEGORIES,
    ProbeConfig,
    along_profile,
    policy_steerer,
    pooled,
    probe,
    record_frames,
)
from d2bc.evaluate.probe import coverage_rows as probe_coverage_rows
from d2bc.evaluate.rollouts import Rollout, rollout
from d2bc.evaluate.samplers import DEFAULT_SAMPLERS, plan, sweep_rows
from d2bc.evaluate.sweep import (
    Checkpoint,
    RolloutLog,
    fingerprint,
    select_checkpoints,
    sweep,
    top_checkpoints,
)
from d2bc.evaluate.video import RolloutVideos, Watchers
from d2bc.experiments import run_preset
from d2bc.experiments.common import Training, method_trainings, train_all, training_seed
from d2bc.experiments.protocol import Context, Experiment
from d2bc.files import atomic_write_bytes, atomic_write_json, one_writer, sha256_json
from d2bc.hardware import describe, precision_name, resolve_device
from d2bc.policies import AlphaSchedule, DiffusionConfig, Policy, PolicyConfig, load_policy
from d2bc.policies.alpha import alpha_label
from d2bc.policies.io import check_policy_fits, read_observation_spec, read_policy_config
from d2bc.policies.registry import method_name, policy_class
from d2bc.progress import tqdm
from d2bc.report import commands as report_commands
from d2bc.report import driving as report_driving
from d2bc.report import probe as report_probe
from d2bc.report.samplers import write_sweep_page
from d2bc.report.seeds import Headline
from d2bc.report.tables import write_csv
from d2bc.runs import RunDir, policy_label, resolve_policy_dir


# --------------------------------------------------------------------------- run configurations
def carla_run(resolution: int, epochs: int, every: int, alpha: AlphaSchedule) -> RunConfig:
    """The paper's CARLA run (Table S3; the route channel lives in the images, not the
    architecture): 4 grayscale frames of `resolution` pixels."""
    data = DataConfig(frame_stack=4, grayscale=True)
    return RunConfig(
        policy=PolicyConfig(
            obs_shape=data.input_shape(resolution, resolution),
            # At reduced resolution keep a 6 x 6 feature map (the paper's 192 -> 6).
            encoder_pool=max(1, resolution // 24),
            # The authors' CARLA sampler: DDPM plus 16 Diffusion-X steps (SPEC; M = 0 is
            # `--set policy.diffusion.extra_steps=0`).
            diffusion=DiffusionConfig(num_steps=20, extra_steps=16),
        ),
        data=data,
        train=TrainConfig(
            epochs=epochs,
            batch_size=32,
            lr=1e-4,
            alpha=alpha,
            checkpoint_every=every,
            eval_every=every,
        ),
    )


def carla_quick_run(epochs: int, every: int, alpha: AlphaSchedule) -> RunConfig:
    """CPU-sized driving, documented deviations: 64x64 BEV (same 38.4 m view), half-width
    encoder and 4 attention heads, lr 3e-4 (fewer epochs), bf16 where the CPU has it.
    """
    config = carla_run(64, epochs, every, alpha)
    config.policy.encoder_channels = (32, 64)
    config.policy.num_heads = 4
    config.train.lr = 3e-4
    config.train.precision = "auto"
    return config


@dataclass(frozen=True)
class DrivingPreset:
    """Experiment-level settings; the model and optimiser live in the run preset."""

    run_preset: str
    trainings: int  # independently trained models per method (seeds: `training_seed`)
    horizon: int = 3000
    rollouts: int = 10  # route-conditioned: random routes per model; route-free: per start
    top_k: int = 5  # route-free: Town01 checkpoints transferred to Town02, per method
    overlay_rollouts: int = 10  # route-free: rollouts drawn from one start (Fig. 6); 0: none
    # Route-free, beside the paper's one fixed start: (starts, rollouts per start) seeded over
    # each town (`multi_starts`) for each method's best Town01 checkpoint (rollout group multistart);
    # None: off.
    multi_start: tuple[int, int] | None = None
    demo_routes: int = ROUTE_FREE_COUNT  # route-free: expert routes recorded
    episode_steps: int | None = None  # cap per expert episode (route-conditioned: 1,900)
    overrides: tuple[str, ...] = field(default_factory=tuple)  # "section.field=value"
    testbed: str = "carla"  # carla (Roach's criteria, CARLA's steering) | legacy (d2bc 0.1)
    # Termination variants: the first selects checkpoints and fills the tables; each other one
    # re-drives the selected checkpoints (rollout group variant-<name>).
    terminations: tuple[str, ...] = ("paper", "authors")
    selection: str = "per_model"  # route-free top-k: per trained model (the paper) | pooled
    # Which checkpoints the sweep (and the probe) evaluates: every saved one, as the paper's
    # selection rule needs, or each run's last alone, as the pre-registered study reads them
    # (docs/results/study.md): its several-start and closed-loop rows are then the last epoch's.
    sweep_epochs: str = "all"
    samplers: bool = True  # each method's best checkpoint with DDPM, Diffusion-X 16, DDIM-10
    # BEV grey levels (`bev.PALETTES`): the paper's, or the authors' code's (an option).
    bev_palette: str = "paper"
    # Trained instead of the registered methods, each `trainings` times: (run-folder slug,
    # policy kind, "section.field=value" overrides of the run preset). Tables name a variant
    # by what it changes (`DrivingExperiment.table_names`). Empty: every registered method.
    variants: tuple[tuple[str, str, tuple[str, ...]], ...] = ()
    probe: bool = False  # the junction probe of every checkpoint (DIR/probe/), in evaluate
    # The closed-loop probe (`closed_loop`) of each method's best Town01 checkpoint on the
    # several-start rollouts, in both towns (DIR/closed-loop/), in evaluate; needs multi_start.
    closed_loop_probe: bool = False
    # Where its window ends past the entry (`ProbeConfig.after_m`, `--after-m`): 12 m
    # (`closed_loop.WINDOW_AFTER_M`), since at 4 m a car still steering between the exits is
    # nearer one exit's route than the other's and reads as a turn (Diffusion-2BC, quick
    # preset, seed 0: 10 "right turns" at 4 m, of which 1 remained at 12 m; known drivers in
    # tests/test_probe.py). This project's choice.
    closed_loop_after_m: float = WINDOW_AFTER_M
    probe_samples: int = 64  # steering samples per probe frame (the issue suggests up to 256)
    # Where the collision proxy ends an episode (`infractions.py`): the roadside (buildings) or
    # the kerb; every rollout also records its kerb-line distance (`kerb_distance_m`).
    collision_at: str = "roadside"
    # Route-conditioned: the Leaderboard Town01 route the expert drives (the paper's presets:
    # 7, which turns only right; docs/results/routes.md tabulates them all).
    training_route: int = TRAINING_ROUTE
    # Recovery demonstrations (`noiser.py`): perturbed episodes beside each clean one; None:
    # the paper's clean demonstrations alone.
    recovery: Recovery | None = None
    # Route-conditioned evaluation routes start at least this far (along the route) before
    # their first junction; 0: anywhere (the paper's presets; see `evaluation_routes`).
    eval_start_clear_m: float = 0.0
    # Route-conditioned: each evaluated best checkpoint drives its own training route too
    # (group own-route), telling compounding error from generalisation.
    own_route: bool = False

    def __post_init__(self) -> None:
        if self.testbed not in TESTBEDS:
            raise D2BCError(f"testbed {self.testbed!r} is unknown: expected one of {TESTBEDS}")
        bad = [t for t in self.terminations if t not in TERMINATIONS]
        if bad or not self.terminations:
            raise D2BCError(f"terminations {self.terminations!r}: expected some of {TERMINATIONS}")
        if self.multi_start is not None and (
            len(self.multi_start) != 2 or min(self.multi_start) < 1
        ):
            raise D2BCError(
                f"multi_start {self.multi_start!r}: expected (starts, rollouts per start), "
                "both >= 1, or None"
            )
        if self.overlay_rollouts < 0:
            raise D2BCError(f"overlay_rollouts {self.overlay_rollouts!r}: expected rollouts "
                            "from one start for Fig. 6, >= 0 (0: no overlay)")  # fmt: skip
        if self.closed_loop_probe and self.multi_start is None:
            raise D2BCError("closed_loop_probe: watches the several-start rollouts; set "
                            "multi_start too")  # fmt: skip
        if not np.isfinite(self.closed_loop_after_m) or self.closed_loop_after_m < 0:
            raise D2BCError(f"closed_loop_after_m {self.closed_loop_after_m!r}: expected a "
                            "distance past the junction entry >= 0 (metres)")  # fmt: skip
        if self.collision_at not in COLLISION_LINES:
            raise D2BCError(
                f"collision_at {self.collision_at!r}: expected one of {COLLISION_LINES}"
            )
        if self.bev_palette not in PALETTES:
            raise D2BCError(f"bev_palette {self.bev_palette!r}: expected one of {sorted(PALETTES)}")
        if self.selection not in SELECTIONS:
            raise D2BCError(f"selection {self.selection!r}: expected one of {SELECTIONS}")
        if not np.isfinite(self.eval_start_clear_m) or self.eval_start_clear_m < 0:
            raise D2BCError(f"eval_start_clear_m {self.eval_start_clear_m!r}: expected a "
                            "distance >= 0 (metres)")  # fmt: skip
        if self.sweep_epochs not in SWEEP_EPOCHS:
            raise D2BCError(f"sweep_epochs {self.sweep_epochs!r}: expected one of {SWEEP_EPOCHS}")
        if self.samplers:  # each compared sampler must run on the preset's noise schedule
            own = self.run_config().policy.diffusion
            for name, fields in SAMPLERS.items():
                try:
                    replace(own, **fields).validate()
                except D2BCError as exc:
                    raise D2BCError(f"samplers: {name} cannot run on this preset ({exc})") from exc

    def run_config(self) -> RunConfig:
        return run_preset(self.run_preset).with_overrides(list(self.overrides))

    def plan(self, store: Path, seed: int) -> list[Training]:
        """The runs `reproduce` trains: every registered method, or the preset's variants."""
        if not self.variants:
            return method_trainings(self.run_config, store, self.trainings, seed)
        plan = []
        for k in range(self.trainings):
            for slug, kind, overrides in self.variants:
                config = self.run_config().with_overrides(list(overrides))
                config.policy.kind = kind
                config.data.store = str(store)
                config.train.seed = training_seed(seed, self.trainings, k)
                config.validate()
                plan.append(Training(f"{slug}-{k}", f"{slug} #{k}", config))
        return plan


SELECTIONS = ("per_model", "pooled")
SWEEP_EPOCHS = ("all", "last")


def swept(checkpoints: list[Checkpoint], which: str) -> list[Checkpoint]:
    """`DrivingPreset.sweep_epochs`: every checkpoint, or each run's last."""
    if which == "all":
        return checkpoints
    last: dict[Path, Checkpoint] = {}
    for c in checkpoints:  # keyed by the run folder: two seeds' folders share run names
        run = Path(c.path).parent.parent
        last[run] = max(last.get(run, c), c, key=lambda k: k.epoch)
    return [c for c in checkpoints if c in last.values()]


TOWNS = ("Town01", "Town02")
OWN_ROUTE_ROLLOUTS = 3  # per swept checkpoint, on its whole training route (this project's choice)
# name -> diffusion-config fields: the paper's DDPM, the authors' CARLA sampler, a fast DDIM.
SAMPLERS = {
    "ddpm": {"sampler": "ddpm", "extra_steps": 0},
    "diffusion-x16": {"sampler": "ddpm", "extra_steps": 16},
    "ddim-10": {"sampler": "ddim", "ddim_steps": 10, "extra_steps": 0},
}


def resolution(exp: DrivingPreset) -> int:
    return int(exp.run_config().policy.obs_shape[-1])


def evaluation_routes(
    town_name: str, count: int, horizon: int, seed: int, data_dir: str | None, exclude: Route,
    clear_m: float = 0.0,
) -> list[Route]:  # fmt: skip
    """`count` seeded random Town01 routes, long enough to outlast the horizon at 6 m/s, none
    sharing more than half its lane samples with the training route, and (`clear_m` > 0)
    none whose first junction lies within `clear_m` metres of its start (a car starts at
    rest; the demonstrations never start at rest before a junction). `clear_m` = 0 draws the
    routes of earlier d2bc versions, unchanged."""
    town, _ = load_town(town_name, data_dir)
    rng = np.random.default_rng([seed, 7919])
    lo = 0.65 * horizon  # metres: 0.65 m per 0.1 s step is above the expert's top speed
    taken, routes = set(exclude.nodes), []
    while len(routes) < count:
        route = random_route(town, rng, lo, lo + 500.0)
        if clear_m > 0 and start_clearance(town, route) < clear_m:
            continue
        if np.mean([n in taken for n in route.nodes]) <= 0.5:
            routes.append(
                Route(route.town, route.nodes, route.xy, route.yaw, f"eval-{len(routes)}")
            )
    return routes


def start_clearance(town: Town, route: Route) -> float:
    """Metres along `route` from its start to its first junction lane sample (its length
    if it meets none)."""
    inside = town.lanes.junction[np.asarray(route.nodes)]
    if not inside.any():
        return route.length
    first = int(np.argmax(inside))
    xy = town.lanes.xy[route.nodes[first]]
    return float(route.cumulative[int(np.argmin(np.hypot(*(route.xy - xy).T)))])


MULTI_START_SEPARATION_M = 60.0  # starts lie at least this far apart (this project's choice)


def multi_starts(
    town_name: str, count: int, seed: int, data_dir: str | None
) -> list[tuple[float, float, float]]:
    """`count` seeded starts spread over the town: lane samples at least CLEAR_M from any
    junction, at least MULTI_START_SEPARATION_M apart (relaxed by 20% at a time where the town
    has no room), in a seeded order."""
    town, _ = load_town(town_name, data_dir)
    lanes = town.lanes
    clear = cKDTree(lanes.xy[lanes.junction]).query(lanes.xy)[0] > CLEAR_M
    candidates = np.flatnonzero(clear & ~lanes.junction)
    order = np.random.default_rng([seed, 104_729, TOWNS.index(town_name)]).permutation(candidates)
    separation = MULTI_START_SEPARATION_M
    while True:
        chosen: list[int] = []
        for node in order:
            if all(np.hypot(*(lanes.xy[node] - lanes.xy[c])) >= separation for c in chosen):
                chosen.append(int(node))
                if len(chosen) == count:
                    return [(float(lanes.xy[n, 0]), float(lanes.xy[n, 1]), float(lanes.yaw[n]))
                            for n in chosen]  # fmt: skip
        separation *= 0.8


def route_free_start(town_name: str, data_dir: str | None) -> tuple[float, float, float]:
    """The documented fixed start of each town: the first pose of its Leaderboard route 0."""
    town, _ = load_town(town_name, data_dir)
    first = leaderboard_routes(town, data_dir=data_dir)[0]
    return float(first.xy[0, 0]), float(first.xy[0, 1]), float(first.yaw[0])


class DrivingExperiment(Experiment[DrivingPreset]):
    """One protocol (route-conditioned or route-free) with its presets and paper values."""

    summary_ends_at = "## Figures"
    films_rollouts = True
    headline_note = (
        "Distances in metres at the preset's horizon, sampler and termination variant (the "
        "settings above); the route-free paper values are in the paper's simulator units. Steer "
        "jitter: the mean |steer_t - steer_t-1| over the method's Town01 sweep. Each seed has its "
        "own demonstrations, models and evaluation."
    )
    executors = ("local", "ray")

    def __init__(self, name: str, route_conditioned: bool, presets: dict[str, DrivingPreset]):
        super().__init__(name, presets)
        self.route_conditioned = route_conditioned

    def table_names(self, exp: DrivingPreset):
        """The table name of a run: its method, plus what it changes against the preset
        (alpha schedule, weight averaging), so that a preset's variants stay apart."""
        base = exp.run_config().train

        def name(config: RunConfig) -> str:
            label, extra = method_name(config.policy.kind), []
            alpha = config.train.alpha
            if policy_class(config.policy.kind).uses_alpha and alpha != base.alpha:
                extra.append(alpha_label(alpha))
            if config.train.epochs != base.epochs:
                extra.append(f"{config.train.epochs} epochs")
            if config.train.ema_decay != base.ema_decay:
                extra.append(
                    f"EMA {config.train.ema_decay:g}" if config.train.ema_decay else "no EMA"
                )
            return f"{label} ({', '.join(extra)})" if extra else label

        return name

    def train_stage(self, ctx: Context, exp: DrivingPreset, store: Path) -> list[Path]:
        return train_all(
            self.name, ctx.out, exp.plan(store, ctx.seed), ctx.progress, ctx.train_precision
        )

    # ------------------------------------------------------------------ stages
    def collect_stage(self, ctx: Context, exp: DrivingPreset) -> Path:
        out, seed, data_dir, progress = ctx.out, ctx.seed, ctx.data_dir, ctx.progress
        town, raster = load_town("Town01", data_dir)
        if self.route_conditioned:
            routes = [training_route(town, data_dir, exp.training_route)]
            max_steps = exp.episode_steps or ROUTE_STEPS
        else:
            routes, max_steps = route_free_routes(town, seed, exp.demo_routes), exp.episode_steps
        config = demonstration_config(
            "Town01", resolution(exp), self.route_conditioned, data_dir, exp.bev_palette
        )
        path = out / "data" / "train.zarr"
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"seed": seed, "experiment": self.name, "max_steps": max_steps}
        if not self.route_conditioned:
            meta["design"] = DESIGN
        elif exp.training_route != TRAINING_ROUTE:  # recorded where it is not the paper's
            meta["training_route"] = exp.training_route
        store = collect_driving(path, routes, config, max_steps, meta, progress, exp.recovery, seed)
        rows, summary = store_coverage(store, data_dir)
        write_csv(path.parent / "coverage.csv", rows)
        if exp.recovery is not None:  # do the perturbed episodes leave the expert's line?
            offsets = lane_offsets(store, data_dir)
            write_csv(path.parent / "offsets.csv", offset_rows(offsets))
            report_driving.plot_offsets(out / "figures" / "dataset_offsets.png", offsets,
                                        f"{self.name}: demonstrations off their lane")  # fmt: skip
        if store.metadata.get("junction_coverage") != summary:
            store.update_metadata({"junction_coverage": summary})
        trajectories = [store.episode(i)["pose"][:, :2] for i in range(store.num_episodes)]
        report_driving.plot_dataset(
            out / "figures" / "dataset_routes.png",
            raster,
            trajectories,
            f"{self.name}: {store.num_episodes} expert routes, {store.num_steps} pairs (Town01)",
        )
        return path

    def evaluate_stage(self, ctx: Context, exp: DrivingPreset, runs: list[Path]) -> str:
        log = self.sweep_stage(ctx, exp, runs)
        return f"{len(log.rows)} rollouts in {ctx.out / 'rollouts.csv'}"

    def sweep_stage(self, ctx: Context, exp: DrivingPreset, runs: list[Path]) -> RolloutLog:
        """Every rollout group of the sweep (see the module docstring), resumable, into
        rollouts.jsonl."""
        out, seed, data_dir, progress = ctx.out, ctx.seed, ctx.data_dir, ctx.progress
        executor = make_executor(ctx.executor, ctx.address, ctx.workers)
        table_name = self.table_names(exp)
        checkpoints = swept(select_checkpoints(runs, None, table_name), exp.sweep_epochs)
        ids = tuple(env_id(t, self.route_conditioned, exp.bev_palette) for t in TOWNS)
        for ckpt in checkpoints:  # before any rollout: every policy must be one of ours
            check_policy_fits(ckpt.path, ids, f"evaluate {self.name}")
        unfinished = [str(run) for run in runs if not RunDir(run).finished]
        if unfinished:  # compute_stage times each run's final policy, after the sweep
            raise D2BCError(
                f"{unfinished[0]}: the training has not finished (no policy/ yet); finish it "
                f"with `d2bc train --resume --out {unfinished[0]}`, then evaluate"
            )
        log = RolloutLog(out)
        main = exp.terminations[0]

        def evaluator_with(**options: Any) -> _Evaluator:
            return _Evaluator(self, exp, seed, data_dir, progress,
                              precision=ctx.inference_precision, **options)  # fmt: skip

        films = (ctx.video, str(out / "videos")) if ctx.video else None
        evaluator = evaluator_with(termination=main, films=films)
        sweep(log, "sweep", checkpoints, ["Town01"], evaluator, progress, executor)
        by_key = {(c.run, c.epoch): c for c in checkpoints}
        towns = ["Town01"] if self.route_conditioned else ["Town01", "Town02"]
        if not self.route_conditioned:
            top = top_checkpoints(
                log.select("sweep", "Town01"), exp.top_k, per_run=exp.selection == "per_model"
            )
            chosen = [by_key[key] for keys in top.values() for key in keys]
            atomic_write_json(
                out / "selection.json", {m: [list(k) for k in v] for m, v in top.items()}
            )
            sweep(log, "transfer", chosen, ["Town02"], evaluator, progress, executor)
            # Fig. 6: more rollouts from the start, at each method's Town01 peak and at its best
            # transferred checkpoint in Town02.
            if exp.overlay_rollouts:
                best02 = top_checkpoints(log.select("transfer", "Town02"), 1)
                overlay = evaluator_with(rollouts=exp.overlay_rollouts)
                peaks = [by_key[keys[0]] for keys in top.values()]
                sweep(log, "overlay", peaks, ["Town01"], overlay, progress, executor)
                sweep(log, "overlay", [by_key[v[0]] for v in best02.values()], ["Town02"],
                      overlay, progress, executor)  # fmt: skip
        # Each method's best Town01 checkpoint under the other variants and samplers.
        best = [
            by_key[keys[0]] for keys in top_checkpoints(log.select("sweep", "Town01"), 1).values()
        ]
        watch = None  # the closed-loop probe of the several starts (a preset's option)
        watched = [(c, t) for c in best for t in towns]
        if not self.route_conditioned and exp.multi_start is not None:
            several = evaluator_with(starts=exp.multi_start)
            if exp.closed_loop_probe:
                config = ProbeConfig(samples=exp.probe_samples, seed=seed,
                                     after_m=exp.closed_loop_after_m)  # fmt: skip
                watch = self._several_start_watch(replace(ctx, out=out / "closed-loop"), exp,
                                                  config, several)  # fmt: skip
                watch.check(watched)
                if isinstance(executor, LocalExecutor):  # driven once, each piece kept as it
                    several = watch  # ends; on Ray the probe below drives them again
            sweep(log, "multistart", best, towns, several, progress, executor)
        if self.route_conditioned and exp.own_route:  # compounding error or generalisation
            own = evaluator_with(termination=main, own_route=True, rollouts=OWN_ROUTE_ROLLOUTS)
            sweep(log, "own-route", checkpoints, ["Town01"], own, progress, executor)
        for variant in exp.terminations[1:]:
            other = evaluator_with(termination=variant)
            sweep(log, f"variant-{variant}", best, towns, other, progress, executor)
        if exp.samplers:
            own = exp.run_config().policy.diffusion
            for name, fields in SAMPLERS.items():
                if replace(own, **fields) == own:
                    continue  # the preset's own sampler: the sweep rows already hold it
                sampled = evaluator_with(termination=main, sampler=fields)
                diffusion = [c for c in best if _sampler_family(c) == "diffusion"]
                sweep(log, f"sampler-{name}", diffusion, ["Town01"], sampled, progress, executor)
        write_csv(out / "rollouts.csv", log.rows)
        self.compute_stage(out, runs, exp, ctx.inference_precision)
        if exp.probe and not self.route_conditioned:
            probe_ctx = replace(ctx, out=out / "probe")
            config = ProbeConfig(samples=exp.probe_samples, seed=seed)
            self.probe_stage(probe_ctx, exp, runs, None, list(TOWNS), config)
        if watch is not None:  # the pieces the several starts kept are read, not measured again
            watch.write(watched)
        return log

    def compute_stage(
        self, out: Path, runs: list[Path], exp: DrivingPreset, precision: str | None = None
    ) -> dict:
        """Measured cost per method: training seconds per 10 epochs (mean over its runs' epochs)
        and inference seconds per 100 single-vehicle steps (final policy, after a warm-up), at
        the evaluation's inference precision (`precision`; None: the saved one), as the rollouts
        ran."""
        device = resolve_device("auto")
        table: dict[str, dict] = {}
        for run in map(Path, runs):
            seconds = [row["epoch_seconds"] for row in RunDir(run).metrics()]
            policy_dir = RunDir(run).policy_dir
            method = self.table_names(exp)(RunDir(run).config())
            entry = table.setdefault(method, {"epoch_seconds": [], "policy": str(policy_dir)})
            entry["epoch_seconds"] += seconds
        for entry in table.values():
            policy = load_policy(entry["policy"], device, precision)
            entry["inference_precision"] = precision_name(policy.config.inference_precision,
                                                          policy.device)  # fmt: skip
            obs = torch.randint(0, 256, (1, *policy.config.obs_shape), dtype=torch.uint8)
            generator = torch.Generator(device=policy.device).manual_seed(0)
            for _ in range(5):
                policy.act(obs.to(policy.device), 1, generator)
            start = time.perf_counter()
            for _ in range(100):
                policy.act(obs.to(policy.device), 1, generator)
            entry["inference_s_per_100_steps"] = time.perf_counter() - start
            entry["train_s_per_10_epochs"] = 10 * float(np.mean(entry.pop("epoch_seconds")))
        result = {"hardware": describe(torch.device(device)), "methods": table}
        atomic_write_json(out / "compute.json", result)
        return result

    def probe(self, args) -> int:
        ctx = Context.of(args)
        exp = self.check(ctx)
        after_m = args.after_m
        if after_m is None:  # the open-loop window, or the one that reads lost cars as lost
            after_m = WINDOW_AFTER_M if args.closed_loop else ProbeConfig.after_m
        config = ProbeConfig(samples=args.samples, seed=ctx.seed, after_m=after_m)
        epochs = set(args.epochs) if args.epochs else None
        runs = [Path(r) for r in args.runs]
        stage = self.closed_probe_stage if args.closed_loop else self.probe_stage
        with one_writer(ctx.out):
            page = stage(ctx, exp, runs, epochs, args.towns, config)
        print(f"probe: {page}")
        return 0

    def _probed_checkpoints(
        self, exp: DrivingPreset, runs: list[Path], epochs: set[int] | None
    ) -> list[Checkpoint]:
        """The checkpoints of `runs` (those of `epochs`) the probe measures, checked first."""
        if self.route_conditioned:
            raise D2BCError(
                f"probe {self.name}: the probe shows no route, so it measures route-free "
                "policies (carla-free); a route-conditioned policy sees its exit in the route"
            )
        table_name = self.table_names(exp)
        checkpoints = select_checkpoints(runs, epochs, table_name)
        if epochs is None:  # a preset's own probe: the checkpoints its sweep evaluates
            checkpoints = swept(checkpoints, exp.sweep_epochs)
        ids = tuple(env_id(t, False, p) for t in TOWNS for p in PALETTES)
        for ckpt in checkpoints:
            check_policy_fits(ckpt.path, ids, f"probe {self.name}")
        return checkpoints

    def closed_probe_stage(
        self,
        ctx: Context,
        exp: DrivingPreset,
        runs: list[Path],
        epochs: set[int] | None,
        towns: list[str],
        config: ProbeConfig,
    ) -> Path:
        """The closed-loop junction probe (`d2bc.evaluate.closed_loop`) of every checkpoint:
        the preset's several-start rollouts, watched at every junction approach; writes the
        files `d2bc.report.probe` lists under `--closed-loop`."""
        checkpoints = self._probed_checkpoints(exp, runs, epochs)
        if exp.multi_start is None:
            raise D2BCError(f"probe --closed-loop {self.name}: the preset has no several-start "
                            "protocol (multi_start) whose rollouts it would watch")  # fmt: skip
        todo = [(c, t) for c in checkpoints for t in towns]
        return self._several_start_watch(ctx, exp, config).write(todo)

    def _several_start_watch(
        self, ctx: Context, exp: DrivingPreset, config: ProbeConfig,
        evaluate: _Evaluator | None = None,
    ) -> JunctionWatch:  # fmt: skip
        """The closed-loop probe of the preset's several-start rollouts (`evaluate`'s, if
        given), into `ctx.out`."""
        starts = exp.multi_start
        evaluate = evaluate or _Evaluator(self, exp, ctx.seed, ctx.data_dir, ctx.progress,
                                          starts=starts, precision=ctx.inference_precision)  # fmt: skip
        rollouts = f"{starts[0]} seeded starts x {starts[1]} (the preset's several-start protocol)"
        return JunctionWatch(evaluate, config, ctx, ctx.out,
                             {"rollouts": rollouts, "horizon": f"{exp.horizon} steps"})  # fmt: skip

    def probe_stage(
        self,
        ctx: Context,
        exp: DrivingPreset,
        runs: list[Path],
        epochs: set[int] | None,
        towns: list[str],
        config: ProbeConfig,
    ) -> Path:
        """The junction probe (`d2bc.evaluate.probe`) of every checkpoint of `runs` (or those
        of `epochs`) in each town; writes the files `d2bc.report.probe` lists."""
        checkpoints = self._probed_checkpoints(exp, runs, epochs)
        out = ctx.out
        out.mkdir(parents=True, exist_ok=True)
        approach_rows, pooled_rows, profile_rows, profiles = [], [], [], []
        bins = np.arange(-config.before_m, config.after_m + 1e-9, 1.0)
        todo = [(c, t) for c in checkpoints for t in towns]
        # "measure": a piece of d2bc 0.2 (the band reading as commitment) is refused, not reused
        settings = {"probe": asdict(config), "inference_precision": ctx.inference_precision,
                    "measure": "mode-mixture"}  # fmt: skip
        items = [(piece_key(c, t), fingerprint("probe", c, t, settings)) for c, t in todo]
        pieces = Parts(out / "parts", "junction probe").resume(
            items, lambda i: self._probe_piece(ctx, *todo[i], config, bins)
        )
        bar = tqdm(zip(todo, pieces, strict=True), total=len(todo), desc="probe",
                   disable=not ctx.progress, unit="checkpoint")  # fmt: skip
        for (ckpt, town), piece in bar:
            approach_rows += piece["approach_rows"]
            pooled_rows += piece["pooled_rows"]
            profile_rows += piece["profile_rows"]
            title = f"{ckpt.method} {ckpt.run} epoch {ckpt.epoch} ({town})"
            profiles.append({"title": title, "shares": np.asarray(piece["shares"])})
        approach_rows = with_training_coverage(approach_rows, checkpoints, ctx.data_dir)
        write_csv(out / "probe_approaches.csv", approach_rows)  # the pieces are the record
        write_csv(out / "probe_pooled.csv", pooled_rows)
        write_csv(out / "probe_profile.csv", profile_rows)
        settings = {"samples per frame": config.samples, "window": f"{-config.before_m:g} to "
                    f"+{config.after_m:g} m", "every": f"{config.frame_every} frames",
                    "min_gap": config.min_gap, "band": round(config.band, 3), "seed": ctx.seed,
                    "inference precision": ctx.inference_precision or "saved"}  # fmt: skip
        report_probe.plot_profiles(out / "figures" / "probe_t_stems.png", profiles, bins)
        page = out / "probe.md"
        by_coverage = probe_coverage_rows(approach_rows, config)
        atomic_write_bytes(
            page, report_probe.probe_page(pooled_rows, settings, by_coverage).encode()
        )
        return page

    @staticmethod
    def _probe_piece(
        ctx: Context, ckpt: Checkpoint, town: str, config: ProbeConfig, bins: np.ndarray
    ) -> dict:
        """The open-loop probe of one checkpoint in one town: its rows of the three tables and
        its profile (the figure's shares per distance bin)."""
        policy = load_policy(ckpt.path, resolve_device("auto"), ctx.inference_precision)
        frames = record_frames(town, read_observation_spec(ckpt.path), config, ctx.data_dir)
        result = probe(frames, policy_steerer(policy, config), config)
        who = {"method": ckpt.method, "run": ckpt.run, "epoch": ckpt.epoch}
        rows = [{**who, **r} for r in result.approach_rows(config)]
        pooled_rows = [
            {**who, "town": town, "frame_set": frame_set, "scope": scope,
             **pooled(rows, config, stems, frame_set), "seconds": round(result.seconds, 1)}
            for frame_set, (scope, stems) in itertools.product(
                ("ambiguous", "decisive"), (("all", False), ("t_stems", True)))
        ]  # fmt: skip
        shares = along_profile(result, bins)
        profile_rows = [{**who, "town": town, "from_m": bins[b], "to_m": bins[b + 1],
                         **dict(zip(CATEGORIES, np.round(row, 4), strict=True))}
                        for b, row in enumerate(shares)]  # fmt: skip
        return {"approach_rows": rows, "pooled_rows": pooled_rows, "profile_rows": profile_rows,
                "shares": shares}  # fmt: skip

    def sample_sweep(self, args) -> int:
        """`d2bc sample-sweep carla-free RUN...`: the junction probe's commitment (T-stems on
        their ambiguous frames, and every approach on its decisive frames) under each sampler,
        beside the milliseconds per action (`d2bc.evaluate.samplers`)."""
        ctx = Context.of(args)
        self.check(ctx)  # the preset and the data folder
        if self.route_conditioned:
            raise D2BCError(f"sample-sweep {self.name}: the probe measures route-free policies "
                            "(carla-free)")  # fmt: skip
        config = ProbeConfig(samples=args.samples or ProbeConfig.samples, seed=ctx.seed)
        found = [resolve_policy_dir(Path(run)) for run in args.runs]
        ids = tuple(env_id(t, False, p) for t in TOWNS for p in PALETTES)
        for _, policy_dir in found:
            check_policy_fits(policy_dir, ids, f"sample-sweep {self.name}")
        todo = plan([(d, policy_label(r, d)) for r, d in found], args.samplers or DEFAULT_SAMPLERS)
        specs = {read_observation_spec(d) for _, d in found}
        if len(specs) > 1:
            raise D2BCError(f"sample-sweep {self.name}: the policies see different inputs "
                            f"({len(specs)} observation specs); sweep them one kind at a time")  # fmt: skip
        (spec,) = specs
        frames = {t: record_frames(t, spec, config, ctx.data_dir) for t in args.towns}
        scopes = {"t_stems_ambiguous": (True, "ambiguous"), "all_decisive": (False, "decisive")}

        def quality(policy: Policy) -> dict[str, float]:
            scores = {}
            for town, town_frames in frames.items():
                result = probe(town_frames, policy_steerer(policy, config), config)
                rows = result.approach_rows(config)
                for scope, (stems, frame_set) in scopes.items():
                    scores[f"{town}_{scope}"] = pooled(rows, config, stems, frame_set)["commitment"]
            return scores

        out = ctx.out
        with one_writer(out):
            rows = sweep_rows(todo, quality, resolve_device("auto"), ctx.inference_precision,
                              args.repeats,
                              lambda what: print(what, flush=True) if ctx.progress else None)  # fmt: skip
            write_csv(out / "sample_sweep.csv", rows)
            columns = {f"{t}_{scope}": f"{t} commitment, {label}" for t in frames
                       for scope, label in (("t_stems_ambiguous", "T-stems (ambiguous frames)"),
                                            ("all_decisive", "all (decisive frames)"))}  # fmt: skip
            settings = {"towns": ", ".join(frames), "samples per frame": str(config.samples),
                        "seed": str(ctx.seed), "machine": describe(resolve_device("auto")),
                        "inference precision": ctx.inference_precision or "saved",
                        "commitment": "the junction probe's share of the samples' mass in some "
                        "exit's mode (`d2bc probe`; d2bc 0.2 read bands instead)"}  # fmt: skip
            page = write_sweep_page(out, rows, columns, settings,
                                    f"{self.name}: samplers, commitment against latency")  # fmt: skip
        print(f"sample-sweep: {page}")
        return 0

    def guide(self, args) -> int:
        """`d2bc guide carla-free RUN...`: route-free checkpoints on the route-conditioned
        protocol's routes (the route not drawn), once as they are ("unguided") and once with
        the routes' navigation commands picking among their samples ("guided",
        `d2bc.evaluate.commands`); a page of distance and route completion per checkpoint."""
        from d2bc.experiments import load_experiment

        ctx = Context.of(args)
        exp = self.check(ctx)
        if self.route_conditioned:
            raise D2BCError(f"guide {self.name}: a route-conditioned policy sees its route; "
                            "guide drives route-free policies (carla-free) by commands")  # fmt: skip
        routes = load_experiment("carla-route")
        route_exp = routes.check(replace(ctx, preset=args.route_preset))
        runs = [Path(r) for r in args.runs]
        checkpoints = select_checkpoints(runs, args.epochs or None, self.table_names(exp))
        ids = tuple(env_id(t, False, p) for t in TOWNS for p in PALETTES)
        for ckpt in checkpoints:
            check_policy_fits(ckpt.path, ids, f"guide {self.name}")
        guidance = Guidance(samples=args.samples, ranks=args.ranks)
        after_m = WINDOW_AFTER_M if args.after_m is None else args.after_m
        watched = ProbeConfig(seed=ctx.seed, after_m=after_m)  # checked before any rollout
        out = ctx.out
        with one_writer(out):
            log = RolloutLog(out)
            for group, how in (("unguided", None), ("guided", guidance)):
                evaluate = _Evaluator(routes, route_exp, ctx.seed, ctx.data_dir, ctx.progress,
                                      precision=ctx.inference_precision, guidance=how,
                                      hide_route=True)  # fmt: skip
                sweep(log, group, checkpoints, args.towns, evaluate, ctx.progress)
            if args.closed_loop:  # the guided rollouts again, watched at every junction
                todo = [(c, t) for c in checkpoints for t in args.towns]
                protocol = {"rollouts": f"the guided rollouts (carla-route {args.route_preset} "
                            f"routes, not drawn; {guidance.samples} samples, ranks "
                            f"{guidance.ranks})"}  # fmt: skip
                JunctionWatch(evaluate, watched, ctx, out / "closed-loop", protocol,
                              lambda town: command_labeller(town, guidance.lookahead_m)).write(todo)  # fmt: skip
            write_csv(out / "rollouts.csv", log.rows)
            settings = {"routes": f"the carla-route {args.route_preset} preset's "
                        f"({route_exp.rollouts} per town, seed {ctx.seed}), not drawn",
                        "towns": ", ".join(args.towns), "samples per step (guided)":
                        str(guidance.samples), "command look-ahead": f"{guidance.lookahead_m:g} m",
                        "sample ranks": guidance.ranks,
                        "inference precision": ctx.inference_precision or "saved"}  # fmt: skip
            page = report_commands.write_guided_page(out, log.rows, settings)
        print(f"guide: {page}")
        return 0

    def report_stage(self, ctx: Context) -> Path:
        return report_driving.write_report(ctx.out, self.name, self.route_conditioned, ctx.data_dir)

    def results_files(self, out: Path) -> list[Path]:
        return [out / "rollouts.csv", out / "checkpoints.csv"]

    def headline(self, out: Path) -> list[Headline]:
        return report_driving.headline(out, self.route_conditioned)


def _sampler_family(ckpt: Checkpoint) -> str:
    """Which samplers a saved policy takes ("diffusion", "flow"; "" for a deterministic one)."""
    return policy_class(read_policy_config(ckpt.path)["kind"]).sampler_family


class JunctionWatch:
    """The closed-loop junction probe (`d2bc.evaluate.closed_loop`) of `evaluate`'s rollouts:
    one piece per (checkpoint, town) in OUT/parts (`d2bc.evaluate.parts`), then the files
    `d2bc.report.probe` lists under `--closed-loop`, in OUT. `protocol` says on the page which
    rollouts were watched; `label_for(town)` gives the recorder's `label` (guide: the active
    command). It is an evaluator too (`settings`, `__call__`): `sweep` with it records the
    rollouts it watches, so they are driven once for both (watching draws no random numbers
    and changes no step, so the rows are the unwatched evaluator's)."""

    def __init__(
        self,
        evaluate: _Evaluator,
        config: ProbeConfig,
        ctx: Context,
        out: Path,
        protocol: dict,
        label_for: Callable[[Town], Callable] | None = None,
    ) -> None:
        self.evaluate, self.config, self.ctx, self.out = evaluate, config, ctx, out
        self.protocol, self.label_for = protocol, label_for
        self.bins = np.arange(-config.before_m, config.after_m + 1e-9, 1.0)
        self.parts = Parts(out / "parts", "closed-loop probe")
        self._identity = {"probe": asdict(config), "protocol": protocol,
                          "labelled": label_for is not None}  # fmt: skip

    def item(self, ckpt: Checkpoint, town: str) -> tuple[str, str]:
        """The (key, fingerprint) of a (checkpoint, town)'s piece."""
        settings = self.evaluate.settings(town) | self._identity
        return piece_key(ckpt, town), fingerprint("closed-loop", ckpt, town, settings)

    def check(self, todo: list[tuple[Checkpoint, str]]) -> None:
        """Refuse, before any work, a finished piece of `todo` from other weights or settings."""
        for ckpt, town in todo:
            self.parts.get(*self.item(ckpt, town))

    def measure(self, ckpt: Checkpoint, town: str) -> tuple[dict, list[Rollout], dict]:
        """One checkpoint's rollouts in one town, watched: the piece (its pass rows, its
        pooled rows and its profile, the figure's shares per distance bin), and the rollouts
        with what the evaluator records beside them."""
        config, ctx = self.config, self.ctx
        town_map = load_town(town, ctx.data_dir)[0]
        label = self.label_for(town_map) if self.label_for is not None else None
        recorder = JunctionRecorder(town_map, config, label=label)
        results, extra = self.evaluate(ckpt, town, watch=recorder)
        recorder.finish([r.ending for r in results])
        policy = load_policy(ckpt.path, resolve_device("auto"), ctx.inference_precision)
        result = closed_loop.measure(recorder, policy_steerer(policy, config))
        who = {"method": ckpt.method, "run": ckpt.run, "epoch": ckpt.epoch, "town": town}
        passes = [{**who, **r} for r in closed_loop.pass_rows(recorder, result)]
        distance = float(np.mean([r.distance for r in results]))
        pooled_rows = [{**who, "scope": scope, "rollouts": len(results),
                        "mean_distance_m": round(distance, 1),
                        **closed_loop.summary(passes, stems, ctx.seed),
                        "rollout_s": extra["wall_s"], "probe_s": round(result.seconds, 1)}
                       for scope, stems in (("all", False), ("t_stems", True))]  # fmt: skip
        piece = {"pass_rows": passes, "pooled_rows": pooled_rows,
                 "shares": result.profile(self.bins)}  # fmt: skip
        return piece, results, extra

    def settings(self, town: str) -> dict:
        return self.evaluate.settings(town)

    def __call__(self, ckpt: Checkpoint, town: str) -> tuple[list[Rollout], dict]:
        """The watched rollouts, for `sweep`; their piece is kept as they end."""
        piece, results, extra = self.measure(ckpt, town)
        self.parts.put(*self.item(ckpt, town), piece)
        return results, extra

    def write(self, todo: list[tuple[Checkpoint, str]]) -> Path:
        """Every piece of `todo` (a finished one read, the others measured), then the pages."""
        out, config, ctx = self.out, self.config, self.ctx
        out.mkdir(parents=True, exist_ok=True)
        pooled_rows, pass_rows, profiles = [], [], []
        items = [self.item(c, t) for c, t in todo]
        pieces = self.parts.resume(items, lambda i: self.measure(*todo[i])[0])
        bar = tqdm(zip(todo, pieces, strict=True), total=len(todo), desc="closed-loop probe",
                   disable=not ctx.progress, unit="checkpoint")  # fmt: skip
        for (ckpt, town), piece in bar:
            pass_rows += piece["pass_rows"]
            pooled_rows += piece["pooled_rows"]
            title = f"{ckpt.method} {ckpt.run} epoch {ckpt.epoch} ({town})"
            profiles.append({"title": title, "shares": np.asarray(piece["shares"])})
        pass_rows = with_training_coverage(pass_rows, [c for c, _ in todo], ctx.data_dir)
        write_csv(out / "closed_loop_pooled.csv", pooled_rows)  # the pieces are the record
        write_csv(out / "closed_loop_passes.csv", pass_rows)
        settings = {**self.protocol, "samples per frame": config.samples,
                    "window": f"{-config.before_m:g} to +{config.after_m:g} m",
                    "min_gap": config.min_gap, "band": round(config.band, 3), "seed": ctx.seed,
                    "inference precision": ctx.inference_precision or "saved"}  # fmt: skip
        report_probe.plot_profiles(out / "figures" / "closed_loop_t_stems.png", profiles,
                                   self.bins, "Closed-loop probe: the policy's own T-stem frames")  # fmt: skip
        page = out / "closed_loop.md"
        text = report_probe.closed_loop_page(pooled_rows, closed_loop.outcome_rows(pass_rows),
                                             settings, closed_loop.coverage_rows(pass_rows))  # fmt: skip
        atomic_write_bytes(page, text.encode())
        return page


DEMOS = ("demos_left", "demos_right", "demos_straight")  # `junction_coverage`'s columns


def with_training_coverage(
    rows: list[dict], checkpoints: list[Checkpoint], data_dir: str | None
) -> list[dict]:
    """Each row (a probed approach, a watched pass) with how many of its checkpoint's training
    demonstrations took each exit of that approach (DIR/data/coverage.csv's counts): does a
    policy fail where its data is thin? Blank in a town it was not trained in, or where its
    run's store is gone or changed."""
    by_store: dict[Path, dict] = {}
    coverage: dict[tuple[str, str], dict] = {}
    for ckpt in {c.run: c for c in checkpoints}.values():  # one per run: its store
        if (store := _store_of(ckpt)) is None:
            continue
        if store.path not in by_store:
            by_store[store.path] = {r["approach"]: r for r in store_coverage(store, data_dir)[0]}
        coverage[(ckpt.run, store_town(store))] = by_store[store.path]
    out = []
    for r in rows:
        demos = coverage.get((r["run"], r["town"]), {}).get(r["approach"])
        out.append({**r, **{k: demos[k] if demos else "" for k in DEMOS}})
    return out


def _store_of(ckpt: Checkpoint) -> EpisodeStore | None:
    """The store a checkpoint's run was trained on, if it is still there unchanged."""
    manifest = ckpt.path.parent.parent / "config.json"  # runs/<run>/checkpoints/epoch_NNNN
    try:
        data = json.loads(manifest.read_text()).get("data") or {}
        store = EpisodeStore.open(data["store"])
    except (OSError, ValueError, KeyError, TypeError, D2BCError):
        return None
    return store if store.fingerprint() == data.get("fingerprint") else None


class _Evaluator:
    """Rolls out one checkpoint in one town with the experiment's protocol."""

    def __init__(
        self,
        experiment: DrivingExperiment,
        exp: DrivingPreset,
        seed: int,
        data_dir: str | None,
        progress: bool,
        rollouts: int | None = None,
        termination: str | None = None,
        sampler: dict | None = None,
        precision: str | None = None,
        starts: tuple[int, int] | None = None,
        guidance: Guidance | None = None,
        hide_route: bool = False,
        films: tuple[int, str] | None = None,
        own_route: bool = False,
    ) -> None:
        self.experiment, self.exp, self.seed = experiment, exp, seed
        self.own_route = own_route  # route-conditioned: drive the training route itself
        # (N, folder): film the first N rollouts of each call (`evaluate.video.RolloutVideos`);
        # filming changes no rollout, so it is no part of the settings.
        self.films = films
        self.guidance = guidance  # navigation commands pick among the policy's samples
        self.hide_route = hide_route  # the route protocol without the route in the view
        self.data_dir, self.progress = data_dir, progress
        self.rollouts = rollouts or exp.rollouts
        self.starts = starts  # route-free: (starts, rollouts each) instead of the fixed start
        self.termination = termination or exp.terminations[0]
        self.sampler = sampler
        self.precision = precision  # --inference-precision: replaces the saved one
        self.device = resolve_device("auto")
        self._options: dict[str, list[dict]] = {}

    def __getstate__(self) -> dict:
        """Pickled for a Ray worker: without the built routes (they hold towns; the worker
        builds its own) and choosing its own device there."""
        return {**self.__dict__, "_options": {}, "device": None, "progress": False}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.device = resolve_device("auto")

    def options(self, town: str) -> list[dict]:
        """The protocol's routes or starts for `town`: built once, the same for every checkpoint."""
        if town not in self._options:
            self._options[town] = self._build_options(town)
        return self._options[town]

    def _build_options(self, town: str) -> list[dict]:
        if self.experiment.route_conditioned:
            town01, _ = load_town("Town01", self.data_dir)
            train_route = training_route(town01, self.data_dir, self.exp.training_route)
            if self.own_route:
                own = Route(train_route.town, train_route.nodes, train_route.xy, train_route.yaw,
                            f"own-{train_route.name}")  # fmt: skip
                return [{"route": own}] * self.rollouts
            routes = evaluation_routes(town, self.rollouts, self.exp.horizon, self.seed,
                                       self.data_dir, train_route, self.exp.eval_start_clear_m)  # fmt: skip
            return [{"route": r} for r in routes]
        if self.starts is not None:
            count, each = self.starts
            poses = multi_starts(town, count, self.seed, self.data_dir)
            return [{"start": p, "name": f"start-{i}"} for i, p in enumerate(poses)
                    for _ in range(each)]  # fmt: skip
        return [{"start": route_free_start(town, self.data_dir)}] * self.rollouts

    def settings(self, town: str) -> dict:
        """What besides the weights decides this evaluator's rollouts in `town`."""
        options = [
            {"route": [int(n) for n in o["route"].nodes]} if "route" in o else o
            for o in self.options(town)
        ]
        settings = {
            "experiment": self.experiment.name,
            "testbed": testbed_label(self.exp.testbed),
            "termination": self.termination,
            "sampler": self.sampler,
            "horizon": self.exp.horizon,
            "seed": self.seed,
            "options": sha256_json(options),
        }
        if self.exp.collision_at != "roadside":
            settings["collision_at"] = self.exp.collision_at
        if self.hide_route:
            settings["route_shown"] = False
        if self.own_route:
            settings["own_route"] = True
        if self.guidance is not None:
            settings["guidance"] = asdict(self.guidance)
        if self.precision is not None:  # `sweep.fingerprint` puts it in the policy's identity
            settings["inference_precision"] = self.precision
        return settings

    def __call__(self, ckpt: Checkpoint, town: str, watch=None) -> tuple[list[Rollout], dict]:
        """The rollouts of `ckpt` in `town` and what to record beside them; `watch` (a
        `closed_loop.JunctionRecorder`) sees every step without changing it."""
        policy: Policy = load_policy(ckpt.path, self.device, self.precision, sampler=self.sampler)
        spec = read_observation_spec(ckpt.path)
        config = DrivingConfig(
            town=town,
            bev=BEVConfig(palette=palette_of(spec.env_id)).scaled(spec.size),
            horizon=self.exp.horizon,
            data_dir=self.data_dir,
        ).with_testbed(self.exp.testbed, self.termination)
        if self.exp.collision_at != "roadside":
            inf = replace(config.infractions, collision_at=self.exp.collision_at)
            config = replace(config, infractions=inf)
        if not self.experiment.route_conditioned:
            config = config.for_route_free()
        if self.hide_route:
            config = replace(config, show_route=False)
        options = self.options(town)
        start = time.perf_counter()
        films = None
        if self.films:
            count, folder = self.films
            films = RolloutVideos(Path(folder), f"{ckpt.run}-epoch_{ckpt.epoch:04d}-{town}", count)
            watch = Watchers(watch, films)
        try:
            results, policy_seconds = rollout(
                policy, config, options, spec, self.seed, self.progress,
                f"{ckpt.run} epoch {ckpt.epoch} {town}", guidance=self.guidance, watch=watch,
            )  # fmt: skip
        finally:
            if films is not None:
                films.close()
        steps = max(r.steps for r in results)
        extra = {
            "testbed": testbed_label(self.exp.testbed),
            "termination": self.termination,
            "sampler": policy.config.sampler_name,
            "horizon": self.exp.horizon,
            "inference_precision": precision_name(policy.config.inference_precision, self.device),
            "wall_s": round(time.perf_counter() - start, 2),
            "policy_ms_per_step": round(1000 * policy_seconds / max(steps, 1), 2),
        }
        return results, extra
