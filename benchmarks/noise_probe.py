"""How strict is a testbed? The PID expert with i.i.d. Gaussian steering noise, per testbed.

The expert drives the 10 Leaderboard Town01 training routes (1,000 steps each) with N(0, sigma)
added to every steering command, as a diffusion policy's per-step sampling noise would be;
the table counts how the episodes end under each testbed (`carla`: Roach's criteria and CARLA's
steering response, the default; `legacy`: d2bc 0.1's wheel rule and instant steering).

    python benchmarks/noise_probe.py --sigma 0.2 --seeds 3 [--data-dir ../shared]
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import numpy as np

from d2bc.envs.driving import DrivingConfig, DrivingEnv
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.routes import leaderboard_routes


def probe(testbed: str, termination: str, sigma: float, seeds: int, data_dir: str | None) -> dict:
    config = DrivingConfig(data_dir=data_dir, horizon=1000).with_testbed(testbed, termination)
    env = DrivingEnv(config)
    endings, distances = Counter(), []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        for route in leaderboard_routes(env.town, data_dir=data_dir):
            env.reset(options={"route": route})
            expert = PIDExpert(route.xy)
            while True:
                action = expert.act(env.state)
                action[0] = np.clip(action[0] + rng.normal(0.0, sigma), -1.0, 1.0)
                *_, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            endings[info["ending"]] += 1
            distances.append(info["distance"])
    return {
        "testbed": testbed,
        "termination": termination,
        "episodes": sum(endings.values()),
        "endings": dict(sorted(endings.items())),
        "mean_distance_m": round(float(np.mean(distances)), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sigma", type=float, default=0.2)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--data-dir", default=None)
    args = parser.parse_args()
    for testbed, termination in (("legacy", "paper"), ("carla", "paper"), ("carla", "authors")):
        print(json.dumps(probe(testbed, termination, args.sigma, args.seeds, args.data_dir)))


if __name__ == "__main__":
    main()
