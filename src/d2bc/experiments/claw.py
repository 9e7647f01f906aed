"""Claw (paper Sec. 5.2, Table 4): four methods x two data fractions, scored on 7 held-out scenes.

d2bc reproduce claw --preset quick|quick-90|quick-flow|paper --out DIR

`quick` trains the four methods on all the data (about 10 minutes on 2 cores, a newcomer's
first run); `quick-90` adds Table 4's 90% column (twice as long); `quick-flow` adds Flow-BC
and Flow-2BC (beyond the paper) to `quick`; `paper` is the paper's setup.

DIR/data/train.zarr          the (image, valid point) pairs
DIR/data/eval_scenes.npz     the 7 held-out scenes with their masks
DIR/runs/<method>-<pct>/     one training run per method and data fraction
DIR/samples/<run>.npz        the 300 sampled actions per evaluation scene
DIR/results.csv              method, data_fraction, mean_distance, mode_coverage, ...
DIR/results_per_scene.csv    the same per evaluation scene
DIR/results.md               the table beside the paper's, and the figures
DIR/figures/samples_<run>.png
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from d2bc.compat import precision_ran_at
from d2bc.config import DataConfig, RunConfig, TrainConfig
from d2bc.envs.claw import ClawScores
from d2bc.envs.claw.dataset import (
    ENV_ID,
    collect_claw,
    eval_scenes,
    load_scenes,
    save_scenes,
)
from d2bc.envs.claw.generator import OBS_SIZE
from d2bc.errors import D2BCError
from d2bc.evaluate.samplers import DEFAULT_SAMPLERS, plan, sweep_rows
from d2bc.experiments import run_preset
from d2bc.experiments.common import Training, train_all
from d2bc.experiments.protocol import Context, Experiment
from d2bc.files import atomic_path, one_writer
from d2bc.hardware import describe, precision_name, resolve_device
from d2bc.policies import AlphaSchedule, DiffusionConfig, Policy, PolicyConfig, load_policy
from d2bc.policies.alpha import alpha_label
from d2bc.policies.io import check_policy_fits, read_policy_config
from d2bc.policies.registry import compared_kinds, method_slug, policy_class
from d2bc.report import paper_values
from d2bc.report.claw import write_report
from d2bc.report.samplers import write_sweep_page
from d2bc.report.seeds import Headline
from d2bc.report.tables import read_csv, write_csv
from d2bc.runs import RunDir, policy_label, resolve_policy_dir


@dataclass(frozen=True)
class Method:
    name: str
    slug: str
    kind: str
    alpha: AlphaSchedule | None = None


# (run-name suffix, schedule) of each alpha schedule a policy trained with one is run under.
Alphas = tuple[tuple[str, AlphaSchedule], ...]
# Table 4's two, for every policy trained with one (Diffusion-2BC).
ALPHAS: Alphas = (("exp", AlphaSchedule("exponential")), ("fixed", AlphaSchedule("fixed", 0.3)))


def methods(kinds: tuple[str, ...] = (), alphas: Alphas = ALPHAS) -> tuple[Method, ...]:
    """Table 4's rows: each of `kinds` (default: every compared policy, `compared_kinds`),
    once per alpha schedule of `alphas` if it takes one."""
    rows = []
    for kind in kinds or compared_kinds():
        cls, slug = policy_class(kind), method_slug(kind)
        if not cls.uses_alpha:
            rows.append(Method(cls.name, slug, kind))
            continue
        for suffix, alpha in alphas:
            rows.append(
                Method(f"{cls.name} ({alpha_label(alpha)})", f"{slug}-{suffix}", kind, alpha)
            )
    return tuple(rows)


def claw_run(epochs: int, precision: str) -> RunConfig:
    """The paper's Claw run (Table S3): one 32 x 32 colour image in."""
    data = DataConfig(frame_stack=1, grayscale=False)
    return RunConfig(
        policy=PolicyConfig(
            obs_shape=data.input_shape(OBS_SIZE, OBS_SIZE),
            action_low=(0.0, 0.0),
            action_high=(1.0, 1.0),
            action_names=("x", "y"),
            # An 8x8 average pool would erase where the objects are on the 8x8 map; keep 4x4.
            encoder_pool=2,
            mse_hidden=(512, 512),
            aux_hidden=(512, 512),
            diffusion=DiffusionConfig(num_steps=50),
        ),
        data=data,
        train=TrainConfig(
            epochs=epochs,
            batch_size=32,
            lr=1e-4,
            lr_schedule="cosine",
            alpha=AlphaSchedule("exponential"),
            checkpoint_every=max(1, epochs // 5),
            precision=precision,
        ),
    )


def claw_quick_run() -> RunConfig:
    """CPU-sized Claw (about 17 minutes for all 8 runs on 2 cores), documented deviations:
    half-width encoder and 4 attention heads (cheaper steps), batch 128 at lr 1e-3 (fewer,
    larger steps), 4 noise draws per image (ours: more denoiser signal per encoder pass) and
    16 Diffusion-X steps at sampling (the authors' CARLA sampler).
    """
    config = claw_run(12, "auto")
    config.policy.encoder_channels = (32, 64)
    config.policy.num_heads = 4
    config.policy.diffusion.noise_draws = 4
    config.policy.diffusion.extra_steps = 16
    config.train.batch_size = 128
    config.train.lr = 1e-3
    return config


RUNS = {"claw/paper": lambda: claw_run(150, "fp32"), "claw/quick": claw_quick_run}


@dataclass
class ClawPreset:
    """Experiment-level settings; model and optimiser settings live in the run preset."""

    num_pairs: int
    run_preset: str
    fractions: tuple[float, ...] = (1.0, 0.9)
    samples_per_scene: int = 300
    objects_per_scene: tuple[int, int] = (1, 3)  # min and max toys in a training scene
    overrides: tuple[str, ...] = field(default_factory=tuple)
    # The policy kinds it trains; empty: every compared one (the paper's, and plugins').
    kinds: tuple[str, ...] = ()
    alphas: Alphas = ALPHAS  # the schedules of each policy that takes one

    def run_config(self) -> RunConfig:
        return run_preset(self.run_preset).with_overrides(list(self.overrides))


PRESETS = {
    "paper": ClawPreset(num_pairs=20_000, run_preset="claw/paper"),
    "quick": ClawPreset(num_pairs=8_000, run_preset="claw/quick", fractions=(1.0,)),
    "quick-90": ClawPreset(num_pairs=8_000, run_preset="claw/quick"),
    # Beyond the paper: the quick runs and the flow-matching policies beside them.
    "quick-flow": ClawPreset(
        num_pairs=8_000,
        run_preset="claw/quick",
        fractions=(1.0,),
        kinds=("mse_bc", "diffusion_bc", "diffusion_2bc", "flow_bc", "flow_2bc"),
    ),
}


SCENES = "data/eval_scenes.npz"  # the held-out scenes, under the experiment folder


def table_name(config: RunConfig) -> str:
    """The table name of the method a run configuration trains."""
    cls = policy_class(config.policy.kind)
    return f"{cls.name} ({alpha_label(config.train.alpha)})" if cls.uses_alpha else cls.name


def run_config(
    exp: ClawPreset, method: Method, fraction: float, store: Path, seed: int
) -> RunConfig:
    config = exp.run_config()
    config.policy.kind = method.kind
    if method.alpha is not None:
        config.train.alpha = method.alpha
    config.data.store = str(store)
    config.data.fraction = fraction
    config.train.seed = seed
    return config.validate()


# ---------------------------------------------------------------------- stages
def collect_stage(out: Path, exp: ClawPreset, seed: int, progress: bool) -> tuple[Path, Path]:
    data = out / "data"
    data.mkdir(parents=True, exist_ok=True)
    store_path, scenes_path = data / "train.zarr", out / SCENES
    store = collect_claw(store_path, exp.num_pairs, seed, progress, exp.objects_per_scene)
    if store.num_episodes < exp.num_pairs:
        raise D2BCError(f"{store_path}: holds {store.num_episodes} pairs, expected {exp.num_pairs}")
    scenes = eval_scenes(seed)
    train_hashes = {hashlib.sha1(img.tobytes()).digest() for img in store.read("obs")}
    leaked = [
        i for i, s in enumerate(scenes) if hashlib.sha1(s.image.tobytes()).digest() in train_hashes
    ]
    if leaked:
        raise D2BCError(f"evaluation scenes {leaked} also occur in the training data")
    with atomic_path(scenes_path) as tmp:
        save_scenes(tmp, scenes)
    return store_path, scenes_path


def trainings(exp: ClawPreset, store: Path, seed: int) -> list[Training]:
    """Every method of Table 4 on every data fraction, as <method>-<percent>."""
    return [
        Training(
            f"{method.slug}-{round(fraction * 100)}",
            f"{method.name} on {fraction:.0%} of the data",
            run_config(exp, method, fraction, store, seed),
        )
        for fraction in exp.fractions
        for method in methods(exp.kinds, exp.alphas)
    ]


def sample_actions(policy: Policy, scenes, samples: int, seed: int) -> np.ndarray:
    """(scenes, samples, 2) actions; all samples of all scenes in one batched call."""
    obs = torch.from_numpy(np.stack([s.image for s in scenes])).permute(0, 3, 1, 2).contiguous()
    generator = torch.Generator(device=policy.device).manual_seed(seed)
    return policy.act(obs, samples, generator).cpu().numpy()


def evaluate_stage(
    out: Path,
    runs: list[Path],
    scenes_path: Path,
    samples: int,
    seed: int,
    precision: str | None = None,
) -> list[dict]:
    scenes = load_scenes(scenes_path)
    rows, scene_rows = [], []
    policies = [resolve_policy_dir(run) for run in runs]  # every one checked before any work
    _merge_rows(out / "results.csv", [], samples, seed, RESULTS)  # rows it would add to
    _merge_rows(out / "results_per_scene.csv", [], samples, seed, PER_SCENE)
    for _, policy_dir in policies:
        check_policy_fits(policy_dir, (ENV_ID,), "evaluate claw")
    (out / "samples").mkdir(parents=True, exist_ok=True)
    for run_dir, policy_dir in policies:
        config = run_dir.config()
        device = resolve_device("auto")
        policy = load_policy(policy_dir, device, precision)
        actions = sample_actions(policy, scenes, samples, seed)
        label = policy_label(run_dir, policy_dir)
        np.savez_compressed(out / "samples" / f"{label}.npz", actions=actions)
        per_scene = [ClawScores.of(a, s) for a, s in zip(actions, scenes, strict=True)]
        base = {
            "method": table_name(config),
            "data_fraction": config.data.fraction,
            "run": label,
            "epoch": read_policy_config(policy_dir)["metadata"].get("epoch"),
            "eval_seed": seed,
            "samples_per_scene": samples,
            "inference_precision": precision_name(policy.config.inference_precision, device),
        }
        for i, (score, scene) in enumerate(zip(per_scene, scenes, strict=True)):
            scene_rows.append(
                {**base, "scene": i, "num_objects": scene.num_objects, **asdict(score)}
            )
        rows.append(
            {
                **base,
                "mean_distance": float(np.mean([s.mean_distance for s in per_scene])),
                "mode_coverage": float(np.mean([s.mode_coverage for s in per_scene])),
                "inside_rate": float(np.mean([s.inside_rate for s in per_scene])),
                "exact_distance": float(np.mean([s.exact_distance for s in per_scene])),
                "samples_per_scene": samples,
                "distance_unit": "mask pixels (1/64 image width)",
            }
        )
    # Runs evaluated before (another `evaluate claw` into the same folder) are kept.
    results = _merge_rows(out / "results.csv", rows, samples, seed, RESULTS)
    per_scene_rows = _merge_rows(
        out / "results_per_scene.csv", scene_rows, samples, seed, PER_SCENE
    )
    write_csv(out / "results.csv", results)
    write_csv(out / "results_per_scene.csv", per_scene_rows)
    return rows


def sample_sweep(args) -> Path:
    """`d2bc sample-sweep claw RUN...`: mean distance (both conventions) and mode coverage on
    the held-out scenes of the runs' experiment folder, under each sampler, beside the
    milliseconds per action (`d2bc.evaluate.samplers`)."""
    out, samples = Path(args.out), args.samples or PRESETS["quick"].samples_per_scene
    policies = [resolve_policy_dir(Path(run)) for run in args.runs]
    scenes_path = policies[0][0].path.parent.parent / SCENES
    if not scenes_path.is_file():
        raise D2BCError(f"{scenes_path}: missing; the runs must lie in a `reproduce claw` folder")
    for _, policy_dir in policies:
        check_policy_fits(policy_dir, (ENV_ID,), "sample-sweep claw")
    labelled = [(d, policy_label(r, d)) for r, d in policies]
    todo = plan(labelled, args.samplers or DEFAULT_SAMPLERS)
    scenes, device = load_scenes(scenes_path), resolve_device("auto")

    def quality(policy: Policy) -> dict[str, float]:
        actions = sample_actions(policy, scenes, samples, args.seed)
        scores = [ClawScores.of(a, s) for a, s in zip(actions, scenes, strict=True)]
        return {k: float(np.mean([getattr(s, k) for s in scores]))
                for k in ("mean_distance", "exact_distance", "mode_coverage")}  # fmt: skip

    with one_writer(out):
        rows = sweep_rows(todo, quality, device, args.inference_precision, args.repeats,
                          lambda what: None if args.no_progress else print(what, flush=True))  # fmt: skip
        write_csv(out / "sample_sweep.csv", rows)
        settings = {
            "scenes": f"{len(scenes)} held-out scenes of {scenes_path}",
            "samples per scene": str(samples),
            "seed": str(args.seed),
            "machine": describe(device),
            "inference precision": args.inference_precision or "saved",
            "distance": "mask pixels: to the nearest valid pixel centre (the paper's), and to "
            "the valid region (0 inside)",
        }
        quality_columns = {"mean_distance": "mean distance (px)",
                           "exact_distance": "distance to the region (px)",
                           "mode_coverage": "mode coverage"}  # fmt: skip
        return write_sweep_page(out, rows, quality_columns, settings, "Claw: samplers, quality "
                                "against latency")  # fmt: skip


# What a results file must hold to be read (d2bc 0.1's files included); checked on every read.
RESULTS = {"method": str, "run": str, "data_fraction": float, "mean_distance": float,
           "mode_coverage": float, "inside_rate": float, "samples_per_scene": int}  # fmt: skip
PER_SCENE = {"method": str, "run": str, "scene": int, "mean_distance": float,
             "mode_coverage": float}  # fmt: skip


def _merge_rows(
    path: Path, new: list[dict], samples: int, seed: int, columns: dict[str, type]
) -> list[dict]:
    """The rows of `path` whose run is not in `new`, then `new`; refuses rows evaluated with
    another sampling seed or sample count (they could not be compared)."""
    if not path.is_file():
        return new
    old = read_csv(path, columns)
    for row in old:
        settings = (row.get("eval_seed"), row.get("samples_per_scene"))
        if row.get("eval_seed") and settings != (str(seed), str(samples)):
            raise D2BCError(
                f"{path}: holds runs evaluated with seed {row['eval_seed']} and "
                f"{row.get('samples_per_scene')} samples per scene, not seed {seed} and {samples}; "
                "use another --out"
            )
    fresh = {r["run"] for r in new}
    return new + [r for r in old if r["run"] not in fresh]


def report_stage(out: Path, scenes_path: Path) -> Path:
    results = out / "results.csv"
    if not results.is_file():
        raise D2BCError(f"{results}: no results yet; run `d2bc evaluate claw` first")
    rows = read_csv(results, RESULTS)
    per_scene = read_csv(out / "results_per_scene.csv", PER_SCENE)
    return write_report(out, rows, per_scene, load_scenes(scenes_path))


# ---------------------------------------------------------------------- the protocol
def headline(out: Path) -> list[Headline]:
    """Table 4 per method and data fraction: both distances and mode coverage of the trained
    runs (checkpoints evaluated on their own by `d2bc evaluate` are left out)."""
    results = out / "results.csv"
    if not results.is_file():
        raise D2BCError(f"{results}: no results yet; run `d2bc evaluate claw` first")
    trained = {p.name for p in (out / "runs").iterdir()} if (out / "runs").is_dir() else set()
    found = []
    for row in read_csv(results, RESULTS):
        if row["run"] not in trained:
            continue
        frac = float(row["data_fraction"])
        label = f"{row['method']}, {frac:.0%} data"
        paper = paper_values.CLAW.get(row["method"])
        ran_at = precision_ran_at(row, RunDir(out / "runs" / row["run"]).policy_dir)
        found += [
            Headline(label, "distance to pixel centres (px)", float(row["mean_distance"]),
                     "" if paper is None else format(paper[0 if frac == 1.0 else 1], "g"),
                     ran_at),
            Headline(label, "distance to the region (px)", float(row["exact_distance"]),
                     precision=ran_at),
            Headline(label, "mode coverage", float(row["mode_coverage"]), precision=ran_at),
        ]  # fmt: skip
    return found


class ClawExperiment(Experiment[ClawPreset]):
    summary_ends_at = "## Samples"
    headline_note = (
        "Distances in mask pixels (1/64 of the image width): to the nearest valid pixel centre "
        "and to the valid region itself (0 inside), the two readings of the paper's metric; the "
        "paper's value is beside the first. Each seed draws new training pairs and new "
        "evaluation scenes."
    )

    def collect_stage(self, ctx: Context, exp: ClawPreset) -> Path:
        return collect_stage(ctx.out, exp, ctx.seed, ctx.progress)[0]

    def train_stage(self, ctx: Context, exp: ClawPreset, store: Path) -> list[Path]:
        return train_all(
            self.name, ctx.out, trainings(exp, store, ctx.seed), ctx.progress, ctx.train_precision
        )

    def evaluate_stage(self, ctx: Context, exp: ClawPreset, runs: list[Path]) -> str:
        scenes_path = ctx.out / SCENES
        if not scenes_path.is_file():
            raise D2BCError(
                f"{scenes_path}: missing; run `d2bc collect claw --out {ctx.out}` first"
            )
        rows = evaluate_stage(ctx.out, runs, scenes_path, exp.samples_per_scene, ctx.seed,
                              ctx.inference_precision)  # fmt: skip
        return "\n".join(
            f"{row['method']:<30} {row['data_fraction']:.0%}  distance "
            f"{row['mean_distance']:.3f} px  coverage {row['mode_coverage']:.3f}"
            for row in rows
        )

    def report_stage(self, ctx: Context) -> Path:
        return report_stage(ctx.out, ctx.out / SCENES)

    def sample_sweep(self, args) -> int:
        print(f"sample-sweep: {sample_sweep(args)}")
        return 0

    def results_files(self, out: Path) -> list[Path]:
        return [out / "results.csv", out / "results_per_scene.csv"]

    def headline(self, out: Path) -> list[Headline]:
        return headline(out)


EXPERIMENT = ClawExperiment("claw", PRESETS)
