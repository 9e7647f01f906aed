"""Keep a finished study seed's small results in the repository, without weights or data.

    python scripts/keep_study.py RUNS/study-q0-s10 [...]     -> docs/results/kept/study-q0-s10/
    python scripts/keep_study.py RUNS/study-q3-s10-mse-bc    -> a part of a seed (one method)
    python scripts/keep_study.py --no-answers RUNS/rq-s10    -> any other finished folder
    python scripts/keep_study.py --no-answers --as NAME RUNS/x  -> kept as docs/results/kept/NAME

Copies the result tables, pages, experiment.json and each run's metrics.jsonl and config.json
(no *.safetensors, no *.zarr, no trainer state), adds cpu.json (the CPU that ran it: model
name and the vector extensions that decide `auto` precision and rounding), and checks that
`d2bc seeds`' headline reading of the copy equals the full folder's. A folder without
results.md (claw) or report.md (driving) is not finished and is refused. Then it rewrites
docs/results/study/so-far/ (`d2bc study` over every kept study folder): the answers as far
as the study has got, each comparison marked *not finished* until all its seeds are in.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KEEP_SUFFIXES = {".csv", ".md", ".json", ".jsonl"}  # no figures: `report` redraws them
# data/ keeps its tables (the driving seeds' demonstration coverage), never the store (.zarr)
SKIP_PARTS = {"checkpoints", "videos"}


def cpu() -> dict:
    info = {"machine": platform.machine(), "model": "", "flags": []}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and not info["model"]:
            info["model"] = value.strip()
        if key.strip() == "flags" and not info["flags"]:
            wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
            info["flags"] = [f for f in value.split() if f in wanted]
    return info


def keep(folder: Path, name: str | None = None) -> Path:
    record = json.loads((folder / "experiment.json").read_text())
    if not ((folder / "results.md").is_file() or (folder / "report.md").is_file()):
        raise SystemExit(f"{folder}: not finished (no results.md or report.md); nothing kept")
    dest = ROOT / "docs" / "results" / "kept" / (name or folder.name)
    if dest.resolve() == folder.resolve():
        raise SystemExit(f"{folder}: already the kept copy")
    if dest.exists():
        shutil.rmtree(dest)
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder)
        if path.is_dir() or path.suffix not in KEEP_SUFFIXES or SKIP_PARTS & set(rel.parts):
            continue
        if any(p.endswith(".zarr") for p in rel.parts):
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, dest / rel)
    (dest / "cpu.json").write_text(json.dumps(cpu(), indent=2) + "\n")
    from d2bc.experiments import load_experiment

    experiment = load_experiment(record["experiment"])
    full, kept = experiment.headline(folder), experiment.headline(dest)
    if full != kept:
        raise SystemExit(f"{dest}: the kept copy reads {len(kept)} headline numbers, the full "
                         f"folder {len(full)}; not the same")  # fmt: skip
    print(f"kept {dest.relative_to(ROOT)}: {len(kept)} headline numbers, as the full folder's")
    return dest


def _by_question_and_seed(folder: Path) -> tuple[str, int, str]:
    """study-q1-s12 and a part, study-q3-s10-diffusion-bc, in question, seed, part order."""
    found = re.fullmatch(r"study-(q\d+)-s(\d+)(?:-(.+))?", folder.name)
    if found is None:
        raise SystemExit(f"{folder}: expected a name study-qN-sS or study-qN-sS-PART")
    return found[1], int(found[2]), found[3] or ""


def refresh_answers() -> Path:
    """`d2bc study` over every kept study folder, into docs/results/study/so-far/."""
    from d2bc.experiments import load_experiment
    from d2bc.report.study import write_study

    results = Path("docs/results")  # relative, so the page names the folders portably
    os.chdir(ROOT)
    kept = sorted(results.glob("kept/study-*"), key=_by_question_and_seed)
    page = write_study(results / "study" / "plan.json", kept, results / "study" / "so-far",
                       load_experiment)  # fmt: skip
    print(f"answers so far: {page}")
    return page


if __name__ == "__main__":
    args = sys.argv[1:]
    answers = "--no-answers" not in args  # a folder outside the study: keep it, nothing else
    args = [a for a in args if a != "--no-answers"]
    name = None
    if "--as" in args:  # one folder, kept under another name
        i = args.index("--as")
        name, args = args[i + 1], args[:i] + args[i + 2 :]
        if len(args) != 1:
            raise SystemExit("--as NAME keeps one folder")
    for arg in args:
        keep(Path(arg).resolve(), name)
    if answers:
        refresh_answers()
