"""One rollout of the expert or a trained policy, saved as a video and a JSON summary.

    d2bc drive --policy expert|CHECKPOINT --town Town02 --route leaderboard:0 --out DIR

The video (rollout.mp4, or rollout.gif with `--video gif`: `d2bc.evaluate.video`) shows the BEV
the policy sees beside a map inset with the trajectory so far.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.env import DrivingConfig, DrivingEnv, palette_of
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.routes import Route, leaderboard_routes, random_route
from d2bc.envs.driving.vector import DrivingVectorEnv
from d2bc.errors import D2BCError
from d2bc.evaluate.runner import policy_decider, run_episodes
from d2bc.evaluate.video import resolve_format, video_writer
from d2bc.files import atomic_write_json
from d2bc.hardware import precision_name, resolve_device
from d2bc.policies import load_policy
from d2bc.policies.io import read_observation_spec
from d2bc.policies.observation import ObservationSpec

EXPERT_VIEW = ObservationSpec(4, True, "current", None, (4, 192, 192))


def pick_route(env: DrivingEnv, spec: str, seed: int, data_dir: str | None) -> Route:
    """ "leaderboard:N" (the N-th route of the town in its Leaderboard file) or "random"."""
    if spec == "random":
        return random_route(env.town, np.random.default_rng(seed), 300.0, 1500.0)
    kind, _, index = spec.partition(":")
    if kind != "leaderboard" or not index.isdigit():
        raise D2BCError(f"--route {spec!r} is invalid: expected 'random' or 'leaderboard:N'")
    routes = leaderboard_routes(env.town, data_dir=data_dir)
    if int(index) >= len(routes):
        raise D2BCError(f"--route {spec!r}: {env.town.name} has {len(routes)} Leaderboard routes")
    return routes[int(index)]


class MapInset:
    """The town map, scaled to `height` pixels, with a trajectory drawn on it."""

    def __init__(self, env: DrivingEnv, height: int) -> None:
        rgb = env.raster.rgb(env.config.bev.palette)
        self.scale = height / rgb.shape[0]
        self.base = cv2.resize(
            rgb, (round(rgb.shape[1] * self.scale), height), interpolation=cv2.INTER_AREA
        )
        self.raster = env.raster

    def draw(self, trajectory: np.ndarray, route: np.ndarray | None) -> np.ndarray:
        image = self.base.copy()
        for xy, colour in ((route, (255, 255, 0)), (trajectory, (0, 255, 0))):
            if xy is not None and len(xy) > 1:
                pts = np.round(self.raster.to_pixels(xy) * self.scale).astype(np.int32)
                cv2.polylines(image, [pts], False, colour, 1)
        tip = np.round(self.raster.to_pixels(trajectory[-1]) * self.scale).astype(int)
        cv2.circle(image, tuple(int(v) for v in tip), 3, (255, 64, 64), -1)
        return image


def drive(
    policy: str,
    town: str,
    route: str,
    out: Path,
    seed: int = 0,
    route_free: bool = False,
    max_steps: int = 3000,
    data_dir: str | None = None,
    progress: bool = True,
    inference_precision: str | None = None,
    video: str = "auto",
) -> dict[str, Any]:
    """`inference_precision` replaces the policy's saved one (None: keep it); the summary
    records the precision the rollout ran at. `video`: mp4, gif or auto (`evaluate.video`)."""
    kind = resolve_format(video)  # before any work
    if max_steps < 1:
        raise D2BCError(
            f"--max-steps {max_steps} is invalid: expected a horizon of at least 1 step"
        )
    if out.exists() and not out.is_dir():
        raise D2BCError(
            f"--out {out}: is a file; expected a folder for rollout.{kind} and summary.json"
        )
    if (out / "summary.json").exists():
        raise D2BCError(
            f"--out {out}: already holds a rollout (summary.json); choose another folder"
        )
    if policy == "expert" and inference_precision is not None:
        raise D2BCError(
            f"--inference-precision {inference_precision}: the PID expert has no network; "
            "give it with --policy CHECKPOINT"
        )
    # The expert drives the paper's input (192 px, 4 gray frames) for the GIF.
    spec, model, precision = EXPERT_VIEW, None, None
    if policy != "expert":
        from d2bc.runs import RunDir

        if RunDir(Path(policy)).finished:  # a finished run folder: its final policy
            policy = str(RunDir(Path(policy)).policy_dir)
        spec = read_observation_spec(policy)
        if not str(spec.env_id or "d2bc/BEVDriving").startswith("d2bc/BEVDriving"):
            raise D2BCError(f"{policy}: trained on {spec.env_id!r}, not on the driving BEV")
        device = resolve_device("auto")
        model = load_policy(policy, device, inference_precision)
        if tuple(spec.shape_chw) != tuple(model.config.obs_shape):  # before anything is written
            raise D2BCError(f"{policy}: its observation builds inputs of shape "
                            f"{tuple(spec.shape_chw)}, its network takes "
                            f"{tuple(model.config.obs_shape)}; the policy folder is inconsistent")  # fmt: skip
        precision = precision_name(model.config.inference_precision, device)
    config = DrivingConfig(
        town=town,
        bev=BEVConfig(palette=palette_of(spec.env_id)).scaled(spec.size),
        horizon=max_steps,
        data_dir=data_dir,
    )
    if route_free:
        config = config.for_route_free()
    envs = DrivingVectorEnv(1, config)
    env = envs.envs[0]
    chosen = pick_route(env, route, seed, data_dir)
    if model is None:
        expert = PIDExpert(chosen.xy)

        def decide(obs: np.ndarray) -> np.ndarray:
            return expert.act(env.state)[None]
    else:
        decide = policy_decider(model, seed, 1)
    zoom = max(1, 384 // env.config.bev.size)  # video frames at least 384 px high
    inset = MapInset(env, env.config.bev.size * zoom)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"rollout.{kind}"
    with video_writer(path, kind, total_frames=max_steps) as write:

        def record(t: int, obs: np.ndarray, done: np.ndarray) -> None:
            view = np.repeat(np.repeat(obs[0], zoom, 0), zoom, 1)
            write(np.concatenate([view, inset.draw(np.array(env.trajectory), chosen.xy)], axis=1))

        episodes = run_episodes(
            decide, envs, [{"route": chosen}], spec, max_steps, progress, f"drive {town}", record
        )
    info = episodes.infos[0]
    summary = {
        "policy": policy,
        "town": town,
        "route": chosen.name,
        "route_length_m": chosen.length,
        "route_conditioned": not route_free,
        "seed": seed,
        "inference_precision": precision,  # as run on this device: fp32 or bf16
        "distance_m": info["distance"],
        "route_completion": info["route_completion"],
        "horizon_completion": info["horizon_completion"],
        "ending": info["ending"],
        "infraction": info["infraction"],
        "steps": info["steps"],
        "video": str(path),
        "trajectory": np.round(np.array(env.trajectory), 3).tolist(),
    }
    atomic_write_json(out / "summary.json", summary)
    return summary
