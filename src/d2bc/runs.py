"""A training run's folder: the one place that knows its layout.

RUN/
  config.json            resolved configuration, versions, hardware, data summary, resumes
  metrics.jsonl          one JSON line per epoch (loss terms, alpha, lr, throughput, eval)
  trainer_state.pt       latest resumable state (model incl. training-only parts, optimiser)
  checkpoints/epoch_NNNN saved inference policies (config.json + model.safetensors), all kept
  policy/                the final inference policy: present once the run has finished
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from d2bc.config import RunConfig
from d2bc.files import read_jsonl

WEIGHTS = "model.safetensors"


@dataclass(frozen=True)
class RunDir:
    path: Path

    def __init__(self, path: str | Path) -> None:
        object.__setattr__(self, "path", Path(path))

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def config_file(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_file(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def state_file(self) -> Path:
        return self.path / "trainer_state.pt"

    @property
    def policy_dir(self) -> Path:
        return self.path / "policy"

    def checkpoint(self, epoch: int) -> Path:
        return self.path / "checkpoints" / f"epoch_{epoch:04d}"

    def checkpoints(self) -> list[tuple[int, Path]]:
        """(epoch, folder) of every saved inference checkpoint, in epoch order."""
        found = []
        for path in (self.path / "checkpoints").glob("epoch_*"):
            if (path / WEIGHTS).is_file() and path.name[6:].isdigit():
                found.append((int(path.name[6:]), path))
        return sorted(found)

    @property
    def finished(self) -> bool:
        return (self.policy_dir / WEIGHTS).is_file()

    @property
    def resumable(self) -> bool:
        return self.state_file.is_file()

    def present(self) -> list[str]:
        """Which parts of a run this folder already holds."""
        parts = ("config.json", "metrics.jsonl", "trainer_state.pt", "checkpoints", "policy")
        return [p for p in parts if (self.path / p).exists()]

    def config(self) -> RunConfig:
        """The recorded configuration, every field present and checked."""
        return RunConfig.of_run(self.path)

    def metrics(self) -> list[dict[str, Any]]:
        """The per-epoch rows (a line torn by a kill left out)."""
        return read_jsonl(self.metrics_file)[0]
