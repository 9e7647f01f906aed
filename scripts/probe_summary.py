"""One Markdown table of several probe folders' pooled rows (`d2bc probe ... --out DIR`), for a
results page: per checkpoint and town, the T-stem shares and commitment of the chosen frames.

    python scripts/probe_summary.py DIR [DIR ...] [--frames ambiguous|decisive] [--scope t_stems|all]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from d2bc.report.tables import markdown_table, read_csv

COLUMNS = {"method": str, "run": str, "epoch": int, "town": str, "frame_set": str, "scope": str,
           "approaches": int, "left": float, "right": float, "straight": float,
           "averaging": float, "outside": float, "commitment": float, "ci_low": float,
           "ci_high": float, "seconds": float}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+")
    parser.add_argument("--frames", default="ambiguous", choices=("ambiguous", "decisive"))
    parser.add_argument("--scope", default="t_stems", choices=("t_stems", "all"))
    args = parser.parse_args()
    rows = [r for d in args.dirs for r in read_csv(Path(d) / "probe_pooled.csv", COLUMNS)
            if r["frame_set"] == args.frames and r["scope"] == args.scope]  # fmt: skip
    rows.sort(key=lambda r: (r["method"], r["town"], int(r["epoch"])))
    header = ["method", "epoch", "town", "approaches", "frames", "left", "right", "straight",
              "averaging", "outside", "commitment (95% CI)", "s"]  # fmt: skip
    print(markdown_table(header, [
        [r["method"], r["epoch"], r["town"], r["approaches"], r.get("frames", ""),
         *(f"{float(r[c]):.3f}" for c in ("left", "right", "straight", "averaging", "outside")),
         f"{float(r['commitment']):.3f} ({float(r['ci_low']):.3f}-{float(r['ci_high']):.3f})",
         f"{float(r['seconds']):.0f}"]
        for r in rows
    ]))  # fmt: skip


if __name__ == "__main__":
    main()
