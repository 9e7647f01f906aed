"""`d2bc seeds`: several reproduce folders of one preset side by side, refused when they are not."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from d2bc.cli import main
from d2bc.errors import D2BCError
from d2bc.report.tables import read_csv
from test_claw import run_tiny


def table_row(page: str, *cells: str) -> list[str]:
    """The cells of the Markdown table row that starts with `cells`."""
    for line in page.splitlines():
        parts = [p.strip() for p in line.strip("|").split("|")]
        if parts[: len(cells)] == list(cells):
            return parts
    raise AssertionError(f"no row {cells} in\n{page}")


def test_claw_seeds_mean_and_spread_come_from_each_folder(tmp_path, monkeypatch, capsys):
    a, b, out = tmp_path / "s0", tmp_path / "s1", tmp_path / "both"
    run_tiny(a, monkeypatch, seed=0)
    run_tiny(b, monkeypatch, seed=1)
    assert main(["seeds", "claw", str(a), str(b), "--out", str(out)]) == 0
    page = (out / "seeds.md").read_text()
    rows = read_csv(out / "seeds.csv")
    assert {r["seed"] for r in rows} == {"0", "1"}
    for folder in (a, b):  # every trained run of each folder, both distances and the coverage
        assert sum(r["folder"] == str(folder) for r in rows) == 8 * 3
    cells = {}
    for seed, folder in ((0, a), (1, b)):
        for r in read_csv(folder / "results.csv"):
            if (r["method"], r["data_fraction"]) == ("MSE-BC", "1.0"):
                cells[seed] = float(r["mean_distance"])
    values = np.array([cells[0], cells[1]])
    row = table_row(page, "MSE-BC, 100% data", "distance to pixel centres (px)")
    assert row[2:] == [f"{cells[0]:.3f}", f"{cells[1]:.3f}", "2", f"{values.mean():.3f}",
                       f"{values.std(ddof=1):.3f}", f"{values.min():.3f}-{values.max():.3f}",
                       "4.02"]  # fmt: skip
    glance = table_row(page, "distance to pixel centres (px)")  # metrics down, rows across
    header = table_row(page, "metric")
    mean, sd = values.mean(), values.std(ddof=1)
    assert glance[header.index("MSE-BC, 100% data")] == f"{mean:.3f} ± {sd:.3f} (2)"
    assert (out / "figures" / "seeds.png").is_file()
    # --against sets the other rows beside one row, seed by seed; an unknown row is refused
    # before anything is written, naming the rows there are.
    paired = tmp_path / "paired"
    assert main(["seeds", "claw", str(a), str(b), "--out", str(paired),
                 "--against", "MSE-BC, 100% data"]) == 0  # fmt: skip
    page = (paired / "seeds.md").read_text()
    assert "Against MSE-BC, 100% data, seed by seed" in page
    assert main(["seeds", "claw", str(a), str(b), "--out", str(tmp_path / "no"),
                 "--against", "MSE-BC"]) == 2  # fmt: skip
    assert (
        "not a row of these folders; expected one of 'MSE-BC, 100% data'" in capsys.readouterr().err
    )
    assert not (tmp_path / "no").exists()
    # Seeds evaluated at different inference precisions are not combined.
    ran_at = read_csv(a / "results.csv")[0]["inference_precision"]
    other = "fp32" if ran_at == "bf16" else "bf16"
    runs = [str(r) for r in sorted((b / "runs").iterdir())]
    evaluate = ["evaluate", "claw", *runs, "--out", str(b), "--preset", "tiny", "--seed", "1"]
    assert main([*evaluate, "--inference-precision", other]) == 0
    assert main(["seeds", "claw", str(a), str(b), "--out", str(tmp_path / "mixed")]) == 2
    assert not (tmp_path / "mixed").exists()
    assert main([*evaluate, "--inference-precision", ran_at]) == 0
    # A folder whose results are missing is named before anything is written.
    (b / "results.csv").unlink()
    assert main(["seeds", "claw", str(a), str(b), "--out", str(tmp_path / "again")]) == 2
    assert not (tmp_path / "again").exists()


def _record(folder, experiment="claw", preset="quick", seed=0, **settings):
    folder.mkdir(parents=True)
    payload = {"experiment": experiment, "preset": preset, "seed": seed,
               "settings": {"run_preset": f"{experiment}/{preset}", "horizon": 3000, **settings}}  # fmt: skip
    (folder / "experiment.json").write_text(json.dumps(payload))
    return str(folder)


@pytest.mark.parametrize(
    ("second", "message"),
    [
        ({"seed": 0}, "seed 0 again"),
        ({"experiment": "carla-free", "seed": 1}, "experiment 'carla-free', expected 'claw'"),
        ({"preset": "paper", "seed": 1}, "preset 'paper', but"),
        ({"seed": 1, "horizon": 1000}, "settings.horizon differs from"),
        ({"seed": "1"}, "field 'seed' is '1', expected an int"),
    ],
)
def test_seeds_refuses_folders_that_are_not_seeds_of_one_preset(tmp_path, capsys, second, message):
    first = _record(tmp_path / "a")
    options = {"experiment": "claw", "preset": "quick", "seed": 1} | second
    other = _record(tmp_path / "b", options.pop("experiment"), options.pop("preset"),
                    options.pop("seed"), **options)  # fmt: skip
    assert main(["seeds", "claw", first, other, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_seeds_needs_two_folders_each_with_a_record(tmp_path, capsys):
    first = _record(tmp_path / "a")
    for dirs, message in (([first], "at least two output folders"),
                          ([first, str(tmp_path / "none")], "none/experiment.json: missing")):  # fmt: skip
        assert main(["seeds", "claw", *dirs, "--out", str(tmp_path / "out")]) == 2
        assert message in capsys.readouterr().err


ABLATION = [["mse-bc", "mse_bc", []], ["diffusion-2bc", "diffusion_2bc", []],
            ["diffusion-2bc-fixed", "diffusion_2bc", ["train.alpha.name=fixed"]]]  # fmt: skip


def test_seeds_combine_parts_of_one_ablation_not_other_runs_of_one_name(tmp_path, capsys):
    """quick-ablation-core beside quick-ablation: the variants both ran are combined, each row
    with the seeds that ran it; a variant of one name but another configuration is not."""
    from d2bc.report.seeds import check_folders

    run = {"run_preset": "carla-free/quick"}
    full = _record(tmp_path / "a", "carla-free", "quick-ablation", 0, variants=ABLATION, **run)
    core = _record(tmp_path / "b", "carla-free", "quick-ablation-core", 1,
                   variants=ABLATION[1:], **run)  # fmt: skip
    found = check_folders("carla-free", [Path(full), Path(core)])
    assert [(f.seed, f.preset) for f in found] == [
        (0, "quick-ablation"),
        (1, "quick-ablation-core"),
    ]
    other = [["diffusion-2bc", "diffusion_2bc", ["train.alpha.name=cosine"]]]
    cases = [
        ({"variants": other}, "variant 'diffusion-2bc' is ['diffusion-2bc', 'diffusion_2bc', "
                              "['train.alpha.name=cosine']], but"),
        ({"variants": ABLATION[:1]}, "no variant in common with the other seeds"),
        ({}, "settings.variants differs from"),
        ({"variants": ABLATION, "horizon": 1000}, "settings.horizon differs from"),
    ]  # fmt: skip
    for k, (settings, message) in enumerate(cases):
        bad = _record(tmp_path / f"c{k}", "carla-free", "quick-ablation", 2, **run, **settings)
        assert main(["seeds", "carla-free", core, bad, "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
        assert not (tmp_path / "out").exists()
    # One seed in parts (`reproduce --variants`): folders of that seed with no variant in
    # common are combined as that seed; a variant run twice for one seed is not.
    part = _record(tmp_path / "p", "carla-free", "quick-ablation", 1, variants=ABLATION[:1], **run)
    found = check_folders("carla-free", [Path(full), Path(core), Path(part)])
    assert [f.seed for f in found] == [0, 1, 1]
    twice = _record(tmp_path / "t", "carla-free", "quick-ablation", 1, variants=ABLATION[:2], **run)
    assert main(["seeds", "carla-free", full, core, twice, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "seed 1 again (also in" in err and len(err.splitlines()) == 1, err


def test_a_part_run_into_the_folder_of_another_part_records_both(tmp_path):
    """`reproduce --variants` into a folder that holds other variants of the same seed and
    settings: experiment.json lists every variant the folder's results hold."""
    from d2bc.experiments.protocol import _with_earlier_variants

    run = {"run_preset": "carla-free/quick", "horizon": 3000}
    folder = Path(_record(tmp_path / "f", "carla-free", "quick-ablation-core", 1,
                          variants=ABLATION[1:], **run))  # fmt: skip
    new = {"experiment": "carla-free", "preset": "quick-ablation", "seed": 1,
           "settings": {**run, "variants": ABLATION[:1]}}  # fmt: skip
    merged = _with_earlier_variants(folder, new)
    assert [v[0] for v in merged["settings"]["variants"]] == [
        *(v[0] for v in ABLATION[1:]),
        "mse-bc",
    ]
    assert {k: v for k, v in merged.items() if k != "settings"} == {
        k: v for k, v in new.items() if k != "settings"
    }
    # another seed, other settings, or no variants: the new record as it is
    for change in ({"seed": 2}, {"settings": {**new["settings"], "horizon": 1000}},
                   {"settings": run}):  # fmt: skip
        assert _with_earlier_variants(folder, {**new, **change}) == {**new, **change}


def test_a_number_two_parts_of_one_seed_both_give_must_agree(tmp_path):
    """Parts of one seed share its data: a number both give (the data's coverage) is taken
    once where it agrees and refused where it does not."""
    from d2bc.report.seeds import Headline, SeedFolder, read_headline_rows

    class Stub:
        name, headline_note = "stub", ""

        def __init__(self, values):
            self.values = values

        def headline(self, out):
            return [Headline("data", "T-stems shown both ways", self.values[out.name])]

    parts = [SeedFolder(tmp_path / n, 1, "p", {}) for n in ("a", "b")]
    assert len(read_headline_rows(Stub({"a": 2.0, "b": 2.0}), parts)) == 1
    with pytest.raises(D2BCError, match="'data', 'T-stems shown both ways' of seed 1 again"):
        read_headline_rows(Stub({"a": 2.0, "b": 3.0}), parts)


def cells(row: str, metric: str, by_seed: dict[int, float]) -> list[dict]:
    """Headline rows as `d2bc seeds` reads them: one per seed."""
    return [{"row": row, "metric": metric, "seed": s, "value": v} for s, v in by_seed.items()]


def test_the_glance_table_gives_a_spread_its_means_decimals():
    from d2bc.report.seeds import glance_table

    rows = [*cells("A", "distance (m)", {0: 491.923, 1: 232.304}),
            *cells("A", "share", {0: 0.985, 1: 0.105}), *cells("B", "distance (m)", {1: 107.798}),
            *cells("B", "passes", {0: 27.0, 1: 27.0})]  # fmt: skip
    lines = {line.split(" | ")[0].strip("| "): line for line in glance_table(rows).splitlines()}
    assert "| 362.1 ± 183.6 (2) | 107.8 (1) |" in lines["distance (m)"]
    assert "| 0.545 ± 0.622 (2) |  |" in lines["share"]
    assert "|  | 27.0 ± 0.0 (2) |" in lines["passes"]


def test_the_paired_table_takes_each_seeds_difference_and_bolds_one_sign():
    from d2bc.report.seeds import paired_table

    rows = [*cells("ref", "m (m)", {0: 100.0, 1: 200.0}), *cells("ref", "share", {0: 0.5, 1: 0.5}),
            *cells("A", "m (m)", {0: 150.0, 1: 260.0}), *cells("A", "share", {0: 0.25, 1: 0.75}),
            *cells("B", "m (m)", {1: 150.0}), *cells("data", "stems", {0: 9.0, 1: 2.0})]  # fmt: skip
    lines = {
        line.split(" | ")[0].strip("| "): line for line in paired_table(rows, "ref").splitlines()
    }
    assert lines["metric"] == "| metric | A | B |"  # "data" has no metric of "ref": left out
    assert lines["m (m)"] == "| m (m) | **+50.0 / +60.0** | seed 1 -50.0 |"  # one: not bold
    assert lines["share"] == "| share | -0.250 / +0.250 |  |"


def test_the_figure_legend_names_a_seed_that_only_a_later_row_has(tmp_path, monkeypatch):
    from d2bc.report import seeds as module

    figures = []
    monkeypatch.setattr(module, "save_figure", lambda fig, path: figures.append(fig))
    rows = [{"row": "A", "metric": "m", "seed": 0, "value": 1.0},
            {"row": "B", "metric": "m", "seed": 0, "value": 2.0},
            {"row": "B", "metric": "m", "seed": 1, "value": 3.0}]  # fmt: skip
    module.plot_seeds(tmp_path / "s.png", rows, [0, 1], "t")
    legend = figures[0].axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["seed 0", "seed 1", "mean"]


def test_seeds_by_a_setting_set_each_row_beside_itself_at_the_first_value(tmp_path, capsys):
    """`--by bev_palette`: seeds of two presets that differ in that one setting; each row is
    named with its value and set beside the same row at the first folder's value, per seed."""
    from d2bc.report.seeds import Headline, check_folders, write_seeds

    run = {"run_preset": "carla-free/quick", "variants": ABLATION[1:]}
    paper = [_record(tmp_path / f"p{s}", "carla-free", "quick-ablation-core", s,
                     bev_palette="paper", **run) for s in (0, 1)]  # fmt: skip
    authors = [_record(tmp_path / f"a{s}", "carla-free", "quick-authors-palette", s,
                       bev_palette="authors", **run) for s in (0, 1)]  # fmt: skip
    dirs = [*paper, *authors]
    found = check_folders("carla-free", [Path(d) for d in dirs], by="bev_palette")
    assert [(f.seed, f.arm) for f in found] == [
        (0, "bev_palette paper"), (1, "bev_palette paper"),
        (0, "bev_palette authors"), (1, "bev_palette authors"),
    ]  # fmt: skip
    other = _record(tmp_path / "h", "carla-free", "quick-authors-palette", 1,
                    bev_palette="authors", **run, horizon=1000)  # fmt: skip
    for args, message in (
        ([paper[0], authors[1]], "preset 'quick-authors-palette', but"),  # without --by
        ([*dirs, "--by", "palette"], "--by 'palette' is not one of its settings; expected one of"),
        ([*dirs, "--by", "variants"], "--by 'variants' is not one of its settings"),  # parts
        ([*paper, "--by", "bev_palette"], "every folder has bev_palette paper"),
        ([paper[0], other, "--by", "bev_palette"], "settings.horizon differs from"),
    ):
        assert main(["seeds", "carla-free", *args, "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
        assert not (tmp_path / "out").exists()

    distance = {"p0": 100.0, "p1": 200.0, "a0": 150.0, "a1": 180.0}

    class Stub:
        name, headline_note = "carla-free", ""

        def headline(self, out):
            share = 0.5 if out.name.startswith("p") else 0.75
            return [Headline("Diffusion-BC", "distance (m)", distance[out.name]),
                    Headline("Diffusion-BC", "share", share)]  # fmt: skip

    page = write_seeds(Stub(), [Path(d) for d in dirs], tmp_path / "out", by="bev_palette")
    text = page.read_text()
    assert "![training]" not in text  # no folder kept its runs' metrics: no training figure
    for folder in (paper[0], authors[1]):
        run = Path(folder) / "runs" / "diffusion-bc-0"
        run.mkdir(parents=True)
        (run / "metrics.jsonl").write_text('{"epoch": 1, "loss": 0.5, "dbc": 0.5}\n')
    page = write_seeds(Stub(), [Path(d) for d in dirs], tmp_path / "again", by="bev_palette")
    assert "![training](figures/training.png)" in page.read_text()
    assert (tmp_path / "again" / "figures" / "training.png").is_file()
    assert "By bev_palette, seed by seed: each row at bev_palette authors minus" in text
    assert table_row(text, "distance (m)", "+50.0 / -20.0") == ["distance (m)", "+50.0 / -20.0"]
    assert table_row(text, "share", "**+0.250 / +0.250**") == ["share", "**+0.250 / +0.250**"]
    header = table_row(text, "metric", "Diffusion-BC, bev_palette paper")  # the glance table
    assert header[1:] == ["Diffusion-BC, bev_palette paper", "Diffusion-BC, bev_palette authors"]
    assert "Settings, the same in every folder but `bev_palette`:" in text


def test_a_page_over_seeds_that_share_a_trained_model_says_so(tmp_path, capsys):
    """Two seeds with a run of the same loss at every epoch (timings aside) hold one model
    twice; the page names the pair. Runs of one seed (an EMA beside its base run) and runs
    that differ in one epoch are not such a pair."""
    from d2bc.report.seeds import Headline, write_seeds

    def epochs(losses, seconds):
        return "".join(json.dumps({"epoch": e + 1, "loss": x, "mse": x, "lr": 3e-4,
                                   "epoch_seconds": seconds, "samples_per_s": 100 / seconds})
                       + "\n" for e, x in enumerate(losses))  # fmt: skip

    dirs = [Path(_record(tmp_path / f"s{s}", "carla-route", "quick", s)) for s in (0, 1)]
    curves = {  # (seed, run) -> losses
        (0, "mse-bc-0"): [0.5, 0.3], (0, "mse-bc-1"): [0.4, 0.2], (0, "mse-bc-ema-1"): [0.4, 0.2],
        (1, "mse-bc-0"): [0.4, 0.2], (1, "mse-bc-1"): [0.4, 0.21],
    }  # fmt: skip
    for (seed, run), losses in curves.items():
        folder = dirs[seed] / "runs" / run
        folder.mkdir(parents=True)
        (folder / "metrics.jsonl").write_text(epochs(losses, seconds=10.0 + seed))

    class Stub:
        name, headline_note = "carla-route", ""

        def headline(self, out):
            return [Headline("MSE-BC", "distance (m)", 100.0 + int(out.name[1:]))]

    text = write_seeds(Stub(), dirs, tmp_path / "out").read_text()
    shared = [line for line in text.splitlines() if "share trained models" in line]
    assert len(shared) == 1
    assert "seed 0's `mse-bc-1` and seed 1's `mse-bc-0` (2 epochs)" in shared[0]
    assert "mse-bc-ema-1" not in shared[0] and "seed 1's `mse-bc-1`" not in shared[0]
    assert "d2bc seeds: warning: seeds share trained models" in capsys.readouterr().err
    for seed, run in ((0, "mse-bc-1"), (0, "mse-bc-ema-1")):  # now every model is its own
        (dirs[seed] / "runs" / run / "metrics.jsonl").write_text(epochs([0.45, 0.25], 10.0))
    again = write_seeds(Stub(), dirs, tmp_path / "again").read_text()
    assert "share trained models" not in again


def test_a_driving_folder_of_an_earlier_version_shares_todays_settings():
    """Settings added to driving presets later (the recovery options) read as their defaults
    in a folder written before them: the same preset and seed, so `d2bc seeds` combines them."""
    import json
    from dataclasses import asdict

    from d2bc.experiments.carla_free import PRESETS
    from d2bc.report.seeds import shared_settings

    today = json.loads(json.dumps(asdict(PRESETS["study"])))
    before = {k: v for k, v in today.items()
              if k not in ("training_route", "recovery", "eval_start_clear_m", "own_route")}  # fmt: skip
    assert shared_settings(before) == shared_settings(today)
    recovery = json.loads(json.dumps(asdict(PRESETS["study-recovery"])))
    assert shared_settings(before) != shared_settings(recovery)
