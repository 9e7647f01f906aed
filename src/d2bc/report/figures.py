"""Saving matplotlib figures: headless backend, atomic writes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from d2bc.files import atomic_path


def save_figure(fig: plt.Figure, path: Path, dpi: int = 110) -> None:
    """Write `fig` as PNG to `path` (through a temporary file) and close it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
