"""CarRacing (paper Supplementary Note S1, Table S1, Figs. S1-S2).

d2bc reproduce carracing --preset quick|paper --out DIR

DIR/data/train.zarr           expert episodes scoring above 900 (RGB frames, actions, rewards)
DIR/runs/<method>-<k>/        training run k of each method
DIR/episodes/<run>.npz        per evaluation track: seed, score, reward per step
DIR/results.csv               one row per (model, track): method, run, seed, score, steps
DIR/report.md, DIR/figures/   Table S1 beside the paper, reward histograms, cumulative rewards
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from d2bc.config import DataConfig, RunConfig, TrainConfig
from d2bc.envs.carracing.env import ENV_ID, MAX_STEPS, SUCCESS_SCORE, make_carracing
from d2bc.envs.carracing.expert import CarRacingExpert
from d2bc.envs.carracing.record import collect_expert
from d2bc.envs.vector import GymVectorEnv
from d2bc.errors import D2BCError
from d2bc.evaluate.runner import policy_decider, run_episodes
from d2bc.experiments import run_preset
from d2bc.experiments.protocol import Context, Experiment
from d2bc.files import atomic_path, sha256_json
from d2bc.hardware import precision_name, resolve_device
from d2bc.policies import AlphaSchedule, DiffusionConfig, Policy, PolicyConfig, load_policy
from d2bc.policies.io import (
    check_policy_fits,
    read_observation_spec,
    read_policy_config,
    results_identity,
)
from d2bc.policies.observation import ObservationSpec
from d2bc.policies.registry import method_name
from d2bc.progress import tqdm
from d2bc.report import paper_values
from d2bc.report.carracing import method_scores, write_report
from d2bc.report.seeds import Headline
from d2bc.report.tables import read_csv, write_csv
from d2bc.runs import RunDir

EVAL_SEED_BASE = 1_000_000  # evaluation tracks: never among the collection seeds below it


def carracing_run(epochs: int, precision: str) -> RunConfig:
    """The paper's CarRacing run (Note S1): 4 grayscale 96 x 96 frames, the first frame
    repeated at an episode's start (gymnasium's FrameStackObservation)."""
    data = DataConfig(frame_stack=4, grayscale=True, stack_start="first")
    return RunConfig(
        policy=PolicyConfig(
            obs_shape=data.input_shape(96, 96),
            action_dim=3,
            action_low=(-1.0, 0.0, 0.0),
            action_high=(1.0, 1.0, 1.0),
            action_names=("steer", "gas", "brake"),
            mse_hidden=(512, 512),
            aux_hidden=(512, 512),
            diffusion=DiffusionConfig(num_steps=50),
        ),
        data=data,
        train=TrainConfig(
            epochs=epochs,
            batch_size=64,
            lr=1e-4,
            alpha=AlphaSchedule("exponential"),
            checkpoint_every=max(1, epochs // 4),
            precision=precision,
        ),
    )


def carracing_quick_run() -> RunConfig:
    """CPU-sized CarRacing, documented deviations: 10 epochs, half-width encoder and 4 attention
    heads, lr 3e-4, bf16 where the CPU has it."""
    config = carracing_run(10, "auto")
    config.policy.encoder_channels = (32, 64)
    config.policy.num_heads = 4
    config.train.lr = 3e-4
    return config


RUNS = {
    "carracing/paper": lambda: carracing_run(80, "fp32"),
    "carracing/quick": carracing_quick_run,
}


@dataclass(frozen=True)
class CarRacingPreset:
    run_preset: str
    episodes: int = 20  # expert episodes kept (each above 900)
    trainings: int = 2
    eval_tracks: int = 100
    max_steps: int = MAX_STEPS  # per evaluation episode (gymnasium's limit; fewer in tests)
    overrides: tuple[str, ...] = field(default_factory=tuple)

    def run_config(self) -> RunConfig:
        return run_preset(self.run_preset).with_overrides(list(self.overrides))


PRESETS = {
    "paper": CarRacingPreset("carracing/paper", episodes=20, trainings=2, eval_tracks=100),
    # 10 expert episodes, one model per method, 20 tracks; model settings in carracing/quick.
    "quick": CarRacingPreset("carracing/quick", episodes=10, trainings=1, eval_tracks=20),
}


def collection_seeds(seed: int) -> range:
    return range(seed * 10_000, seed * 10_000 + 10_000)


def evaluation_seeds(seed: int, count: int) -> list[int]:
    return [EVAL_SEED_BASE + seed * 10_000 + j for j in range(count)]


def rollout_policy(
    policy: Policy,
    seeds: list[int],
    spec: ObservationSpec,
    seed: int,
    progress: bool,
    desc: str,
    max_steps: int = MAX_STEPS,
) -> np.ndarray:
    """Rewards (tracks, max_steps) of one policy on every track at once, one batched call per
    step (every track in every call, finished ones included); NaN after an episode's end."""
    envs = GymVectorEnv([make_carracing() for _ in seeds])
    decide = policy_decider(policy, seed, len(seeds))
    try:
        options = [{"seed": s} for s in seeds]
        return run_episodes(decide, envs, options, spec, max_steps, progress, desc).rewards
    finally:
        envs.close()


def expert_rewards(
    seeds: list[int], progress: bool = False, max_steps: int = MAX_STEPS
) -> np.ndarray:
    """The scripted expert's rewards (tracks, MAX_STEPS; NaN after the end) on the tracks."""
    env, expert = make_carracing(), CarRacingExpert()
    rewards = np.full((len(seeds), max_steps), np.nan, np.float32)
    for i, s in enumerate(tqdm(seeds, desc="expert", disable=not progress)):
        env.reset(seed=s)
        expert.reset(env)
        for t in range(max_steps):
            _, r, terminated, truncated, _ = env.step(expert.act())
            rewards[i, t] = r
            if terminated or truncated:
                break
    env.close()
    return rewards


def _reusable(file: Path, fingerprint: str) -> bool:
    """Whether `file` holds episodes of exactly this model and these settings; episodes of
    anything else are an error, never reused or silently replaced."""
    if not file.is_file():
        return False
    with np.load(file) as data:
        recorded = json.loads(str(data["label"])).get("fingerprint")
    if recorded != fingerprint:
        raise D2BCError(
            f"{file}: holds episodes of other weights or evaluation settings (seed, tracks, "
            "steps); evaluate into another --out, or delete the file to redo it"
        )
    return True


def _save_rewards(path: Path, seeds: list[int], rewards: np.ndarray, label: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    steps = rewards.shape[1] - np.argmax(~np.isnan(rewards)[:, ::-1], axis=1)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(
            f, seeds=np.array(seeds), rewards=np.nan_to_num(rewards), steps=steps,
            label=json.dumps(label),
        )  # fmt: skip


# ---------------------------------------------------------------------- stages
def collect_stage(out: Path, exp: CarRacingPreset, seed: int, progress: bool) -> Path:
    path = out / "data" / "train.zarr"
    path.parent.mkdir(parents=True, exist_ok=True)
    store, tried = collect_expert(
        path, exp.episodes, collection_seeds(seed), SUCCESS_SCORE, progress
    )
    kept = [t["score"] for t in tried if t["kept"]]
    print(f"[carracing] {store.num_episodes} expert episodes, {store.num_steps} pairs; "
          f"{len(kept)}/{len(tried)} tries above {SUCCESS_SCORE:.0f}")  # fmt: skip
    return path


def evaluate_stage(
    out: Path,
    runs: list[Path],
    exp: CarRacingPreset,
    seed: int,
    progress: bool,
    precision: str | None = None,
) -> list[dict]:
    """Every model (and the expert) on the same held-out tracks. A model's episodes are kept
    and reused only for the same weights and settings (its fingerprint); another model in a
    run folder of the same name is refused before any work."""
    seeds = evaluation_seeds(seed, exp.eval_tracks)
    device = resolve_device("auto")
    # "rollouts": how policy episodes are run (batch-independent since the shared runner), so
    # episodes of the earlier variable-batch loop are evaluated again, never mixed in.
    settings = {"tracks": seeds, "max_steps": exp.max_steps, "seed": seed}
    policy_settings = {**settings, "rollouts": "batch-independent"}
    for run in map(Path, runs):  # every run checked before the expert's episodes
        if not RunDir(run).finished:
            raise D2BCError(f"{run}: not a finished training run (no policy/model.safetensors)")
        check_policy_fits(RunDir(run).policy_dir, (ENV_ID,), "evaluate carracing")
    expert_file = out / "episodes" / "expert.npz"
    if not _reusable(expert_file, sha256_json(settings)):
        _save_rewards(
            expert_file,
            seeds,
            expert_rewards(seeds, progress, exp.max_steps),
            {"method": "expert", "run": "expert", "fingerprint": sha256_json(settings)},
        )
    todo = []
    for run in map(Path, runs):
        policy_dir = RunDir(run).policy_dir
        identity = results_identity(policy_dir, device, precision)
        fingerprint = sha256_json({**policy_settings, **identity})
        file = out / "episodes" / f"{run.name}.npz"
        if not _reusable(file, fingerprint):
            todo.append((run, policy_dir, file, fingerprint))
    for run, policy_dir, file, fingerprint in todo:
        config = read_policy_config(policy_dir)
        policy = load_policy(policy_dir, device, precision)
        spec = read_observation_spec(policy_dir)
        rewards = rollout_policy(
            policy, seeds, spec, seed, progress, f"evaluate {run.name}", exp.max_steps
        )
        label = {
            "method": method_name(config["policy"]["kind"]),
            "run": run.name,
            "fingerprint": fingerprint,
            "inference_precision": precision_name(policy.config.inference_precision, device),
        }
        _save_rewards(file, seeds, rewards, label)
    rows = []
    for file in sorted((out / "episodes").glob("*.npz")):
        with np.load(file) as data:
            label = json.loads(str(data["label"]))
            for s, r, n in zip(data["seeds"], data["rewards"], data["steps"], strict=True):
                rows.append(
                    {**label, "track_seed": int(s), "score": float(r.sum()), "steps": int(n)}
                )
    write_csv(out / "results.csv", rows)
    return rows


RESULTS = {"method": str, "run": str, "track_seed": int, "score": float}  # checked on read


def report_stage(out: Path) -> Path:
    results = out / "results.csv"
    if not results.is_file():
        raise D2BCError(f"{results}: no results yet; run `d2bc evaluate carracing` first")
    return write_report(out, read_csv(results, RESULTS), SUCCESS_SCORE)


# ---------------------------------------------------------------------- the protocol
def headline(out: Path) -> list[Headline]:
    """Table S1 per method (the expert too): mean reward and the share of episodes above 900."""
    results = out / "results.csv"
    if not results.is_file():
        raise D2BCError(f"{results}: no results yet; run `d2bc evaluate carracing` first")
    found = []
    for method, scores in method_scores(read_csv(results, RESULTS)).items():
        paper = paper_values.CARRACING.get(method)
        found += [
            Headline(method, "reward", float(scores.mean()),
                     "" if paper is None else f"{paper[0]:.2f} ± {paper[1]:.2f}"),
            Headline(method, "% above 900", float(100 * np.mean(scores > SUCCESS_SCORE)),
                     "" if paper is None or paper[2] is None else f"{paper[2]:.0f}"),
        ]  # fmt: skip
    return found


class CarRacingExperiment(Experiment[CarRacingPreset]):
    summary_ends_at = "!["
    headline_note = (
        "Reward: the mean over all episodes of all models of a method on the seed's evaluation "
        "tracks (each seed draws its own collection and evaluation tracks)."
    )

    def collect_stage(self, ctx: Context, exp: CarRacingPreset) -> Path:
        return collect_stage(ctx.out, exp, ctx.seed, ctx.progress)

    def evaluate_stage(self, ctx: Context, exp: CarRacingPreset, runs: list[Path]) -> str:
        rows = evaluate_stage(ctx.out, runs, exp, ctx.seed, ctx.progress, ctx.inference_precision)
        return f"{len(rows)} episodes in {ctx.out / 'results.csv'}"

    def report_stage(self, ctx: Context) -> Path:
        return report_stage(ctx.out)

    def results_files(self, out: Path) -> list[Path]:
        return [out / "results.csv"]

    def headline(self, out: Path) -> list[Headline]:
        return headline(out)


EXPERIMENT = CarRacingExperiment("carracing", PRESETS)
