"""The junction probe's calibration on known noisy policies, as a table.

    D2BC_DATA_DIR=../shared python scripts/probe_calibration.py [--samples 64] [--seed 0]

On the real ambiguous T-stem frames of Town01 (the expert's references; the frames recorded
as `d2bc probe` records them), four known policies blurred by N(0, sd) for sd from 0 to half
the median gap of the exits: a 50/50 mixture of the two exits, their mean, the left exit
alone, and straight ahead (0). For each: the mode-mixture commitment and coverage
(`probe.mode_shares`, `probe.coverage`) and d2bc 0.2's band reading (`probe.classify`).
tests/test_probe.py asserts the criteria; this prints the numbers behind them.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from d2bc.evaluate.probe import ProbeConfig, classify, coverage, mode_shares, record_frames
from d2bc.policies.observation import ObservationSpec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    spec = ObservationSpec(4, True, "current", None, (4, 32, 32))
    frames = record_frames("Town01", spec, ProbeConfig(), os.environ.get("D2BC_DATA_DIR"))
    stems = np.array([a.t_stem for a in frames.approaches])[frames.approach]
    refs = frames.references[frames.ambiguous & stems]
    gaps = np.array([np.ptp(r[np.isfinite(r)]) for r in refs])
    print(f"{len(refs)} ambiguous T-stem frames, expert gap {gaps.min():.3f}-{gaps.max():.3f} "
          f"(median {np.median(gaps):.3f}); {args.samples} samples per frame, seed {args.seed}")  # fmt: skip
    rng = np.random.default_rng(args.seed)
    n, s = len(refs), args.samples
    left, right = refs[:, 0], refs[:, 1]
    centres = {
        "mixture": lambda: np.where(
            rng.integers(2, size=(n, s)) == 0, left[:, None], right[:, None]
        ),
        "mean": lambda: np.repeat(((left + right) / 2)[:, None], s, 1),
        "left only": lambda: np.repeat(left[:, None], s, 1),
        "straight": lambda: np.zeros((n, s)),
    }
    print(
        "| noise sd | " + " | ".join(f"{k}: commitment / coverage / band" for k in centres) + " |"
    )
    print("|---" * (len(centres) + 1) + "|")
    for sd in np.linspace(0.0, np.median(gaps) / 2, 11):
        cells = []
        for make in centres.values():
            steer = make() + rng.normal(0.0, sd, (n, s))
            shares = mode_shares(steer, refs)
            band = classify(steer, refs, 1 / 3)[:, :3].sum(1).mean()
            cells.append(f"{shares[:, :3].sum(1).mean():.2f} / {coverage(shares, refs).mean():.2f}"
                         f" / {band:.2f}")  # fmt: skip
        print(f"| {sd:.3f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
