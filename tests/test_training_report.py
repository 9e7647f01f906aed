"""The report's measured sections: Training, each run's loss terms per epoch read from
RUN/metrics.jsonl, and Compute, read from compute.json."""

from __future__ import annotations

import json

import pytest

from d2bc.report.driving import compute_table
from d2bc.report.training import last_generative_loss, run_curves, training_section


def _metrics(folder, rows):
    folder.mkdir(parents=True)
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_the_training_table_sums_the_generative_weight_and_reads_each_term(tmp_path):
    runs = {"d2bc-0": "Diffusion-2BC", "mse-0": "MSE-BC", "flow-0": "Flow-BC", "gone-0": "X"}
    alphas = [1.0, 0.5, 0.25]  # the generative loss weighs 0, 0.5 and 0.75 of each epoch
    _metrics(tmp_path / "runs" / "d2bc-0", [
        {"epoch": e + 1, "loss": 1.0, "mse": 0.1 / (e + 1), "dbc": 2.0 / (e + 1), "alpha": a,
         "epoch_seconds": 10.0} for e, a in enumerate(alphas)])  # fmt: skip
    _metrics(tmp_path / "runs" / "mse-0", [{"epoch": 1, "loss": 0.2, "mse": 0.2}])
    _metrics(tmp_path / "runs" / "flow-0", [{"epoch": 1, "loss": 0.7, "fm": 0.7, "alpha": 0.0}])
    assert list(run_curves(tmp_path, runs)) == ["d2bc-0", "mse-0", "flow-0"]  # gone-0: no file
    lines = training_section(tmp_path, runs, "t")
    rows = "\n".join(lines).splitlines()
    table = {line.split(" | ")[1]: line for line in rows if line.startswith("| ")}
    assert table["d2bc-0"] == ("| Diffusion-2BC | d2bc-0 | 3 | 1.25 | 2.0000 | 1.0000 (2) | "
                               "0.6667 | 0.0333 | 30 |")  # fmt: skip
    assert table["mse-0"] == "| MSE-BC | mse-0 | 1 |  |  |  |  | 0.2000 | 0 |"
    assert table["flow-0"].startswith("| Flow-BC | flow-0 | 1 | 1.00 | 0.7000 |")
    assert (tmp_path / "figures" / "training.png").is_file()
    assert last_generative_loss(tmp_path, "d2bc-0") == 2.0 / 3
    assert last_generative_loss(tmp_path, "mse-0") is None
    assert last_generative_loss(tmp_path, "gone-0") is None
    assert training_section(tmp_path / "none", runs, "t") == []  # no metrics kept: no section


def test_a_folder_of_deterministic_runs_draws_without_a_legend_warning(tmp_path, recwarn):
    _metrics(tmp_path / "runs" / "mse-0", [{"epoch": 1, "loss": 0.2, "mse": 0.2}])
    assert training_section(tmp_path, {"mse-0": "MSE-BC"}, "t")
    assert not [w for w in recwarn if "legend" in str(w.message)]


def test_the_compute_table_lists_every_timed_method_beside_the_papers_where_it_has_one(tmp_path):
    """A method the paper did not time (a flow policy) still gets its measured row."""
    timed = {"train_s_per_10_epochs": 1688.0, "inference_s_per_100_steps": 0.67}
    methods = {"Flow-BC": {**timed, "inference_precision": "fp32"}, "Diffusion-2BC": timed}
    (tmp_path / "compute.json").write_text(json.dumps({"hardware": "h", "methods": methods}))
    rows = [line for line in compute_table(tmp_path).splitlines() if line.startswith("| ")]
    assert rows[1:] == ["| Diffusion-2BC | 1688 s | 0.67 s | 10 min | 32 s |",
                        "| Flow-BC | 1688 s | 0.67 s (fp32) |  |  |"]  # fmt: skip


def _checkpoint(epoch: int, mean: float, std: float, rollouts: int = 5, group: str = "sweep"):
    return {"group": group, "town": "Town01", "method": "Diffusion-BC", "run": "diffusion-bc-0",
            "epoch": epoch, "rollouts": rollouts, "distance_mean": mean, "distance_std": std,
            "distance_min": mean - std, "distance_max": mean + std}  # fmt: skip


def test_the_paper_rule_names_a_tie_between_its_top_two_and_the_last_epoch_is_reported():
    """Seed 0's exponential peak: epoch 6 over epoch 8 by 0.026 m at the same 232 m stop,
    a tie; a peak clear of its runner-up by many standard errors is not; the table adds
    every method at the last epoch, whatever the rule picked."""
    from d2bc.report.driving import free_table, selection_note, tie_margin

    tied = [_checkpoint(6, 232.126, 0.4), _checkpoint(8, 232.100, 0.5), _checkpoint(4, 120.0, 9)]
    assert selection_note(tied, "sweep", "Town01", "Diffusion-BC").startswith("tie with ep 8")
    clear = [_checkpoint(6, 300.0, 5.0), _checkpoint(8, 232.1, 5.0)]
    assert selection_note(clear, "sweep", "Town01", "Diffusion-BC").startswith("clear of ep 8")
    # the margin: Welch's 95% half-width over rollouts (population sd in the table), >= 1%
    assert tie_margin(*clear) == pytest.approx(1.96 * (2 * 25 / 4) ** 0.5)
    assert tie_margin(_checkpoint(1, 500, 0), _checkpoint(2, 499, 0)) == pytest.approx(5.0)
    assert selection_note(tied[:1], "sweep", "Town01", "Diffusion-BC") == ""
    page = free_table(tied)
    assert "tie with ep 8" in page
    (last,) = [line for line in page.splitlines() if "at the last epoch" in line]
    assert "232.1 (ep 8)" in last


def test_the_leaderboard_driving_score_by_hand():
    """Completion x penalty: a completed clean route 100; a collision at 40% keeps 0.65 of
    it; time outside the lanes costs its share of the route; a deviation costs nothing."""
    from d2bc.evaluate.driving_score import driving_score

    clean = {"ending": "route_completed", "route_completion": 0.99, "steps": 500}
    assert driving_score(clean) == {"route_completion": 100.0, "penalty": 1.0,
                                    "driving_score": 100.0}  # fmt: skip
    crash = {"ending": "collision", "route_completion": 0.4, "steps": 200}
    assert driving_score(crash)["driving_score"] == pytest.approx(40 * 0.65)
    # authors' termination: 50 of 500 steps outside, 80% completed -> 8% of the route outside
    wide = {"ending": "horizon", "route_completion": 0.8, "steps": 500, "outside_lane_steps": 30,
            "wrong_lane_steps": 20}  # fmt: skip
    assert driving_score(wide)["penalty"] == pytest.approx(1 - 0.08)
    deviated = {"ending": "route_deviation", "route_completion": 0.3, "steps": 100}
    assert driving_score(deviated)["driving_score"] == pytest.approx(30.0)
