"""The manoeuvres of every Leaderboard Town01 training route: which one to train on?

For each route, what the expert's first 1,900 steps (a route-conditioned store's clean
episode, the paper's "about 1,900 pairs") drive through: left and right junction turns,
straight crossings, left and right curves outside junctions (with their summed heading
change), the share of steps whose label steers harder than |0.2|, then the counts over the
whole route. Rules: `d2bc.envs.driving.manoeuvres`. Prints a Markdown table.

    python scripts/route_table.py --data-dir ../shared > /tmp/routes.md
"""

from __future__ import annotations

import argparse

from d2bc.envs.driving.demonstrations import ROUTE_STEPS, route_survey
from d2bc.envs.driving.env import load_town
from d2bc.envs.driving.routes import leaderboard_routes
from d2bc.report.tables import markdown_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data-dir", help="folder with maps/ and routes/ (default: $D2BC_DATA_DIR)"
    )
    parser.add_argument("--steps", type=int, default=ROUTE_STEPS, help="expert steps per route")
    args = parser.parse_args()
    town, _ = load_town("Town01", args.data_dir)
    rows = route_survey(town, leaderboard_routes(town, data_dir=args.data_dir), args.steps,
                        args.data_dir)  # fmt: skip
    header = ["route", "length (m)", f"driven in {args.steps} steps (m)", "left turns",
              "right turns", "straight crossings", "left curves (deg)", "right curves (deg)",
              "steps with abs(steer) > 0.2", "whole route: left / right turns, crossings"]  # fmt: skip
    lines = [[r["route"].removeprefix("leaderboard-"), r["length_m"], r["driven_m"],
              r["left turn"], r["right turn"], r["straight crossing"],
              f"{r['left curve']} ({r['left curve deg']:g})",
              f"{r['right curve']} ({r['right curve deg']:g})",
              f"{100 * r['steer_over_0.2']:.1f}%",
              f"{r['whole left turn']} / {r['whole right turn']}, {r['whole straight crossing']}"]
             for r in rows]  # fmt: skip
    print(markdown_table(header, lines))


if __name__ == "__main__":
    main()
