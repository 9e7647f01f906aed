"""Reading what earlier d2bc versions wrote (`d2bc.compat`), and the one spelling of samplers."""

from __future__ import annotations

from dataclasses import replace

from d2bc.compat import precision_ran_at, rollout_value
from d2bc.experiments.driving import SAMPLERS
from d2bc.policies import DiffusionConfig


def test_each_compared_sampler_is_named_as_its_rows_name_it():
    for name, fields in SAMPLERS.items():
        assert replace(DiffusionConfig(num_steps=20), **fields).sampler_name == name
    assert DiffusionConfig(sampler="ddim").sampler_name == "ddim-20"  # ddim_steps None: all 20
    assert DiffusionConfig(sampler="ddim", ddim_steps=5, extra_steps=4).sampler_name == "ddim-5-x4"


def test_rows_written_before_a_column_existed_read_as_what_they_meant():
    old = {"stage": "sweep", "sampler": "ddpm+x16"}  # a d2bc 0.1 row
    assert rollout_value(old, "sampler") == "diffusion-x16"
    assert rollout_value({"sampler": "ddpm+x0"}, "sampler") == "ddpm"
    assert (
        rollout_value(old, "testbed") == "legacy" and rollout_value(old, "termination") == "paper"
    )
    assert rollout_value(old, "kerb_distance_m") == ""
    assert rollout_value({"sampler": "ddim-10"}, "sampler") == "ddim-10"


def test_a_rows_own_precision_wins_and_a_missing_checkpoint_is_unknown(tmp_path):
    assert precision_ran_at({"inference_precision": "bf16"}, tmp_path / "gone") == "bf16"
    assert precision_ran_at({}, tmp_path / "gone") == ""
