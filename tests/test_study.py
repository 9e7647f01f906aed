"""The pre-registered study's analysis: its statistics against scipy, its plan's errors, and a
run over kept folders."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from d2bc.errors import D2BCError
from d2bc.experiments import load_experiment
from d2bc.report.study import _p, holm, load_plan, paired_ratio, write_study

ROOT = Path(__file__).resolve().parents[1]
KEPT = ROOT / "docs" / "results" / "kept"


def test_paired_ratio_matches_scipys_paired_t_test_and_its_interval():
    rng = np.random.default_rng(3)
    control = rng.lognormal(0.0, 0.3, 12)
    arm = control * rng.lognormal(-0.1, 0.2, 12)  # noisy, not equal to its reference
    found = paired_ratio(np.log(arm / control), draws=2000)
    oracle = stats.ttest_rel(np.log(arm), np.log(control))
    assert found["p"] == pytest.approx(oracle.pvalue)
    low, high = oracle.confidence_interval(0.95)
    assert (found["t_low"], found["t_high"]) == pytest.approx((math.exp(low), math.exp(high)))
    assert found["ratio"] == pytest.approx(math.exp(np.mean(np.log(arm / control))))
    assert found["boot_low"] < found["ratio"] < found["boot_high"]
    assert math.isnan(paired_ratio(np.array([0.1]), 100)["p"])  # one seed: no test


def test_holm_adjusts_in_step_down_order():
    # by hand: sorted 0.01, 0.03, 0.04 -> 3 x 0.01, max(0.03, 2 x 0.03), max(0.06, 0.04)
    assert holm([0.04, 0.01, 0.03]) == pytest.approx([0.06, 0.03, 0.06])
    assert holm([0.5, float("nan")])[0] == pytest.approx(0.5)


def test_a_p_value_below_four_places_is_printed_as_its_bound():
    assert [_p(x) for x in (3e-6, 4.9e-5, 0.01234, 1.0, float("nan"))] == [
        "< 0.0001", "< 0.0001", "0.0123", "1.0000", "-"]  # fmt: skip


def _plan(tmp_path, **change) -> Path:
    question = {"id": "Q0", "experiment": "claw-alpha", "preset": "quick", "seeds": [0, 1],
                "metric": "distance to pixel centres (px)", "better": "lower",
                "control": "Diffusion-BC, 100% data", "paper_claim": True,
                "arms": ["Diffusion-2BC (fixed 0.3), 100% data",
                         "Diffusion-2BC (exponential), 100% data"],
                "smallest_powered_ratio": 1.25}  # fmt: skip
    question.update(change)
    path = tmp_path / "plan.json"
    path.write_text(json.dumps({"alpha": 0.05, "bootstrap": 1000, "questions": [question]}))
    return path


def test_the_study_reads_kept_folders_and_answers_only_when_every_seed_is_in(tmp_path):
    folders = [KEPT / "claw-alpha-s0", KEPT / "claw-alpha-s1"]
    page = write_study(_plan(tmp_path), folders, tmp_path / "out", load_experiment)
    rows = {r["arm"]: r for r in _csv(tmp_path / "out" / "study.csv")}
    exp = rows["Diffusion-2BC (exponential), 100% data"]
    # seed 0: 1.707 / 1.202; seed 1: 1.070 / 0.857 (the kept results)
    assert float(exp["ratio"]) == pytest.approx(math.exp((math.log(1.7073 / 1.2021)
                                                          + math.log(1.0699 / 0.8575)) / 2), rel=1e-3)  # fmt: skip
    assert exp["n"] == "2" and "no difference detected" in exp["verdict"]
    assert "study.md" in str(page)
    assert (tmp_path / "out" / "figures" / "q0.png").is_file()  # the forest plot, on the page
    assert "](figures/q0.png)" in page.read_text()
    assert f"`{KEPT / 'claw-alpha-s0'}`: ?" in page.read_text()  # kept before CPUs were
    # the data under the ratios: seed 0's distances (results.md of the kept folder)
    assert "| 0 | 1.202 | " in page.read_text() and "| 1 | 0.857 | " in page.read_text()
    coverage = [float(r["mode_coverage"]) for d in folders
                for r in _csv(d / "results.csv") if r["method"] == "Diffusion-BC"]  # fmt: skip
    assert f"| mode coverage | Diffusion-BC, 100% data | 2/2 | {np.mean(coverage):.3f} |" in (
        page.read_text())  # fmt: skip
    unfinished = write_study(_plan(tmp_path, seeds=[0, 1, 2]), folders, tmp_path / "o2",
                             load_experiment)  # fmt: skip
    assert "not finished (2 of 3 seeds)" in unfinished.read_text()
    one = write_study(_plan(tmp_path, seeds=[0]), folders[:1], tmp_path / "o1", load_experiment)
    assert "no test (fewer than 2 seeds)" in one.read_text()  # no p, so no verdict of a test
    assert "no difference detected" not in one.read_text()


def test_the_answers_name_the_cpu_that_ran_each_folder(tmp_path):
    folders = [tmp_path / d for d in ("claw-alpha-s0", "claw-alpha-s1")]
    for d in folders:
        shutil.copytree(KEPT / d.name, d)
    (folders[0] / "cpu.json").write_text(json.dumps({"model": "AMD EPYC", "flags": ["avx2"]}))
    page = write_study(_plan(tmp_path), folders, tmp_path / "out", load_experiment).read_text()
    assert f"`{folders[0]}`: AMD EPYC avx2" in page and f"`{folders[1]}`: ?" in page


def test_a_bad_plan_or_an_unregistered_seed_is_refused_naming_it(tmp_path):
    with pytest.raises(D2BCError, match=r"questions\[0\]: field 'better'"):
        load_plan(_plan(tmp_path, better="smaller"))
    with pytest.raises(D2BCError, match="field 'seeds'"):
        load_plan(_plan(tmp_path, seeds=[]))
    folders = [KEPT / "claw-alpha-s0", KEPT / "claw-alpha-s1"]
    with pytest.raises(D2BCError, match="seed 1 is not registered for Q0"):
        write_study(_plan(tmp_path, seeds=[0, 5]), folders, tmp_path / "out", load_experiment)
    with pytest.raises(D2BCError, match="is in no question"):
        write_study(_plan(tmp_path, preset="paper"), folders, tmp_path / "out", load_experiment)


def test_the_registered_plan_loads():
    alpha, _, questions = load_plan(ROOT / "docs" / "results" / "study" / "plan.json")
    assert alpha == 0.05 and [q.id for q in questions] == ["Q0", "Q1", "Q2", "Q3"]
    assert all(len(q.seeds) == 12 for q in questions[:3])
    pilot = questions[3]  # descriptive: its methods' completions, no comparison
    assert (
        pilot.seeds == (10,)
        and pilot.comparisons == ()
        and pilot.metrics == ("Table 5 completion",)
        and pilot.describe == ("MSE-BC", "Diffusion-BC", "Diffusion-2BC")
    )


def test_a_descriptive_question_names_methods_and_no_arms(tmp_path):
    with pytest.raises(D2BCError, match=r"field 'describe'.*no arms or controls beside it"):
        load_plan(_plan(tmp_path, describe=["MSE-BC"]))  # _plan's question has arms


def _csv(path: Path) -> list[dict]:
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


def test_the_study_preset_trains_as_the_quick_preset_and_reads_the_last_epoch(tmp_path):
    """Registered: the study preset's training is the quick preset's (the same data, encoder,
    epochs and seeds), its arms the ablation's, the EMA twin the exponential run but for the
    average; its sweep reads each run's last checkpoint alone."""
    from dataclasses import replace

    from d2bc.evaluate.sweep import Checkpoint
    from d2bc.experiments.carla_free import PRESETS
    from d2bc.experiments.driving import swept

    study, quick = PRESETS["study"], PRESETS["quick"]
    evaluation = ("variants", "sweep_epochs", "top_k", "probe", "closed_loop_probe", "samplers",
                  "overlay_rollouts", "terminations")  # fmt: skip
    assert replace(study, **{f: getattr(quick, f) for f in evaluation}) == quick
    runs = {t.run: t.config for t in study.plan(tmp_path / "store.zarr", 12)}
    assert sorted(runs) == ["diffusion-2bc-0", "diffusion-2bc-ema-0", "diffusion-2bc-fixed-0",
                            "diffusion-bc-0", "mse-bc-0"]  # fmt: skip
    by_kind = {t.config.policy.kind: t.config for t in
               quick.plan(tmp_path / "store.zarr", 12) if t.config.policy.kind}  # fmt: skip
    for name, kind in (("mse-bc-0", "mse_bc"), ("diffusion-bc-0", "diffusion_bc"),
                       ("diffusion-2bc-0", "diffusion_2bc")):  # fmt: skip
        assert runs[name].to_dict() == by_kind[kind].to_dict(), name
    twin = runs["diffusion-2bc-ema-0"].to_dict()
    assert twin["train"].pop("ema_decay") == 0.999
    plain = runs["diffusion-2bc-0"].to_dict()
    assert plain["train"].pop("ema_decay") == 0.0 and twin == plain
    # the sweep: each run's last checkpoint
    ckpts = [Checkpoint("m", run, e, tmp_path / run / "checkpoints" / f"epoch_{e:04d}")
             for run in ("a", "b") for e in (2, 4, 8)]  # fmt: skip
    assert [(c.run, c.epoch) for c in swept(ckpts, "last")] == [("a", 8), ("b", 8)]
    assert swept(ckpts, "all") == ckpts


def test_the_twin_check_reads_equal_and_different_training_losses(tmp_path):
    from d2bc.report.study import twin_check

    for run, losses in (("a", [0.5, 0.4]), ("b", [0.5, 0.4]), ("c", [0.5, 0.41])):
        (tmp_path / "runs" / run).mkdir(parents=True)
        (tmp_path / "runs" / run / "metrics.jsonl").write_text(
            "".join(json.dumps({"epoch": e + 1, "loss": v}) + "\n" for e, v in enumerate(losses))
        )
    same, differ = twin_check(tmp_path, [("a", "b"), ("a", "c")])
    assert "trained identically (the same loss at all 2 epochs)" in same
    assert "**differ**" in differ
