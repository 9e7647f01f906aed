"""What the outputs of earlier d2bc versions mean, in one place: every reader of an older file
asks here instead of guessing.

- Rollout rows (`evaluate.sweep.RolloutLog`) name their group "group", once "stage"
  (`upgrade_rollout_row`, applied when a log is opened). They gained columns over time:
  `rollout_value` gives what a row written before a column existed meant (d2bc 0.1: the `legacy` testbed, the paper's
  termination, the run's own sampler, no kerb line).
- Results rows written before the `inference_precision` column ran at the policy's saved
  precision (no override existed then): `precision_ran_at`.
- Saved configurations: a field added later names what its absence meant in its dataclass
  metadata ("absent"), read by `d2bc.typed.from_dict`; policies saved before `stack_start`
  stacked with the current frame (`policies.observation`); stores written before the commit
  record are read from their episode ends (`data.store`).
- What cannot be read is refused with the step that reads it (`CHANGELOG.md`, "what an older
  output folder needs"), never silently reinterpreted.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

from d2bc.hardware import resolve_device
from d2bc.policies.io import inference_precision
from d2bc.runs import WEIGHTS

# Rollout-row columns added after d2bc 0.1 -> the value a row without the column meant.
ROLLOUT_DEFAULTS = {
    "termination": "paper",
    "testbed": "legacy",
    "sampler": "",
    "kerb_distance_m": "",
}


def upgrade_rollout_row(row: dict[str, Any]) -> dict[str, Any]:
    """A rollout row as this version writes it: the rollout group was called "stage" before
    d2bc 0.2 (a word the protocol's collect/train/evaluate/report stages also used)."""
    if "group" not in row and "stage" in row:
        row = {"group": row["stage"], **{k: v for k, v in row.items() if k != "stage"}}
    return row


def rollout_value(row: dict[str, Any], column: str) -> Any:
    value = row.get(column)
    if value is None:
        return ROLLOUT_DEFAULTS[column]
    if column == "sampler" and str(value).startswith("ddpm+x"):  # the spelling before d2bc 0.2
        extra = int(str(value)[len("ddpm+x") :])
        return f"diffusion-x{extra}" if extra else "ddpm"
    return value


# Driving-preset settings added after earlier folders were written -> what their absence
# meant (`DrivingPreset`'s defaults then): a folder of d2bc 0.3 and one of today's of the
# same preset and seed are the same settings (`report.seeds.shared_settings`).
DRIVING_SETTING_DEFAULTS = {"training_route": 7, "recovery": None, "eval_start_clear_m": 0.0,
                            "own_route": False}  # fmt: skip


def with_setting_defaults(settings: dict[str, Any]) -> dict[str, Any]:
    """A driving experiment's recorded settings with the later fields' defaults filled in."""
    if "terminations" not in settings:  # not a driving preset
        return settings
    return {**DRIVING_SETTING_DEFAULTS, **settings}


PAPER_COLUMNS = {"paper_ending": "ending", "paper_completion": "completion",
                 "paper_route_completion": "route_completion", "paper_distance_m": "distance_m",
                 "paper_ended_at": "ended_at"}  # fmt: skip


def paper_value(row: dict[str, Any], column: str) -> Any:
    """Where the paper termination variant would have ended a rollout (a `PAPER_COLUMNS`
    column): its own column; for a row written before it existed, its main column where the
    row ran under the paper variant (the same thing), else None (unknown)."""
    value = row.get(column)
    if value is not None:
        return value
    return row.get(PAPER_COLUMNS[column]) if rollout_value(row, "termination") == "paper" else None


@cache
def _saved_precision(checkpoint: Path) -> str:
    return inference_precision(checkpoint, resolve_device("auto"))


def precision_ran_at(row: dict[str, Any], checkpoint: Path) -> str:
    """The precision a results row ran at: its own column, else (rows written before it existed)
    its checkpoint's saved precision where the weights are still there, else "" (unknown)."""
    if row.get("inference_precision"):
        return str(row["inference_precision"])
    return _saved_precision(checkpoint) if (checkpoint / WEIGHTS).is_file() else ""
