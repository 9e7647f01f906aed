"""Embedded driving simulator speed, and the PID expert on every Leaderboard route.

Steps per second include the vehicle update, the infraction checks and rendering the BEV
(192x192 by default), on one thread. Prints one JSON object.

    python benchmarks/bench_env.py --json [--size 192] [--data-dir ../shared]
"""

from __future__ import annotations

import json
import os
import time

import cv2
import numpy as np
import torch

from common import benchmark_parser
from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.env import DrivingConfig, DrivingEnv
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.routes import leaderboard_routes


def main() -> None:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--data-dir", default=os.environ.get("D2BC_DATA_DIR"))
    args = parser.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    results, total_steps, total_time = [], 0, 0.0
    for town in ("Town01", "Town02"):
        config = DrivingConfig(
            town=town, bev=BEVConfig().scaled(args.size), horizon=100_000, data_dir=args.data_dir
        )
        env = DrivingEnv(config)
        for route in leaderboard_routes(env.town, data_dir=args.data_dir):
            expert = PIDExpert(route.xy)
            env.reset(options={"route": route})
            start = time.perf_counter()
            while True:
                _, _, terminated, truncated, info = env.step(expert.act(env.state))
                if terminated or truncated:
                    break
            elapsed = time.perf_counter() - start
            total_steps += info["steps"]
            total_time += elapsed
            results.append(
                {
                    "town": town,
                    "route": route.name,
                    "length_m": round(route.length, 1),
                    "ending": info["ending"],
                    "distance_m": round(info["distance"], 1),
                    "route_completion": round(info["route_completion"], 4),
                    "steps": info["steps"],
                }
            )
    report = {
        "steps_per_second_one_thread": round(total_steps / total_time, 1),
        "bev_size": args.size,
        "expert_routes_completed": f"{sum(r['ending'] == 'route_completed' for r in results)}/{len(results)}",
        "expert_infractions": sum(
            r["ending"] not in ("route_completed", "horizon") for r in results
        ),
        "expert_mean_route_completion": round(
            float(np.mean([r["route_completion"] for r in results])), 4
        ),
        "routes": results,
    }
    print(json.dumps(report, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
