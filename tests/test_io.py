"""Saving and loading policies: safetensors + readable JSON, clear errors on damaged files."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from conftest import tiny_policy_config
from d2bc.errors import D2BCError
from d2bc.policies import ActionNormalizer, build_policy, load_policy, save_policy


def trained_like(kind: str):
    """A policy with non-trivial BatchNorm statistics (as after training)."""
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config(kind), ActionNormalizer([-2.0], [0.5]))
    policy.train()
    for _ in range(3):
        policy.loss(
            {
                "obs": torch.randint(0, 255, (8, 2, 16, 16), dtype=torch.uint8),
                "action": torch.rand(8, 1) - 1.5,
            },
            0.3,
        )
    return policy.eval()


@pytest.mark.parametrize("kind", ["mse_bc", "diffusion_bc", "diffusion_2bc", "flow_bc", "flow_2bc"])
def test_round_trip_gives_identical_actions(tmp_path, kind):
    policy = trained_like(kind)
    save_policy(policy, tmp_path / "p", {"epoch": 3})
    loaded = load_policy(tmp_path / "p")
    assert not loaded.training
    obs = torch.randint(0, 255, (2, 2, 16, 16), dtype=torch.uint8)
    a = policy.act(obs, 5, torch.Generator().manual_seed(1))
    b = loaded.act(obs, 5, torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    config = json.loads((tmp_path / "p" / "config.json").read_text())
    assert config["kind"] == kind and config["normalizer"] == {"low": [-2.0], "high": [0.5]}
    assert config["metadata"] == {"epoch": 3}


@pytest.mark.parametrize("kind", ["diffusion_2bc", "flow_2bc"])
def test_inference_artefact_excludes_the_aux_head(tmp_path, kind):
    save_policy(trained_like(kind), tmp_path / "p")
    keys = load_file(str(tmp_path / "p" / "model.safetensors")).keys()
    assert keys and not any(k.startswith("aux_head") for k in keys)
    assert load_policy(tmp_path / "p").aux_head is None


def test_missing_folder(tmp_path):
    with pytest.raises(D2BCError, match=r"missing config\.json"):
        load_policy(tmp_path / "nowhere")


def test_truncated_weights(tmp_path):
    save_policy(trained_like("mse_bc"), tmp_path / "p")
    weights = tmp_path / "p" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(D2BCError, match=r"model\.safetensors: unreadable or truncated"):
        load_policy(tmp_path / "p")


def test_mismatched_weights_name_the_tensors(tmp_path):
    save_policy(trained_like("mse_bc"), tmp_path / "p")
    weights = tmp_path / "p" / "model.safetensors"
    state = load_file(str(weights))
    state["head.0.weight"] = torch.zeros(3, 3)
    del state["head.2.bias"]
    save_file(state, str(weights))
    with pytest.raises(D2BCError, match=r"missing \['head\.2\.bias'\].*head\.0\.weight"):
        load_policy(tmp_path / "p")


def test_bad_config_json(tmp_path):
    save_policy(trained_like("mse_bc"), tmp_path / "p")
    cfg = tmp_path / "p" / "config.json"
    cfg.write_text("{not json")
    with pytest.raises(D2BCError, match="not valid JSON"):
        load_policy(tmp_path / "p")
    cfg.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(D2BCError, match="expected 'd2bc-policy'"):
        load_policy(tmp_path / "p")


@pytest.mark.parametrize("kind", ["mse_bc", "diffusion_bc"])
def test_bf16_inference_stays_close_to_fp32(kind):
    """The encoder in bf16 (`inference_precision`) moves actions by bf16 rounding only; the
    denoiser stays fp32, so the same generator gives nearly the same samples."""
    policy = trained_like(kind)
    obs = torch.randint(0, 255, (4, 2, 16, 16), dtype=torch.uint8)
    policy.config.inference_precision = "fp32"
    fp32 = policy.act(obs, 3, torch.Generator().manual_seed(0))
    policy.config.inference_precision = "bf16"
    bf16 = policy.act(obs, 3, torch.Generator().manual_seed(0))
    assert bf16.dtype == torch.float32
    assert not torch.equal(bf16, fp32)  # it really ran in bf16
    torch.testing.assert_close(bf16, fp32, atol=0.05, rtol=0.0)


def test_a_policy_saved_before_inference_precision_existed_loads_as_fp32(tmp_path):
    from d2bc.evaluate.sweep import Checkpoint, fingerprint
    from d2bc.files import sha256_json
    from d2bc.policies.io import weights_digest

    save_policy(trained_like("mse_bc"), tmp_path / "p")
    assert load_policy(tmp_path / "p").config.inference_precision == "auto"  # today's default
    cfg = tmp_path / "p" / "config.json"
    payload = json.loads(cfg.read_text())
    del payload["policy"]["inference_precision"]
    cfg.write_text(json.dumps(payload))
    assert load_policy(tmp_path / "p").config.inference_precision == "fp32"
    # ... and its sweep fingerprint is the one computed before the field existed.
    ckpt = Checkpoint("MSE-BC", "run", 1, tmp_path / "p")
    before = sha256_json({"stage": "s", "town": "Town01", "weights": weights_digest(cfg.parent),
                          "settings": {"seed": 0}})  # fmt: skip
    assert fingerprint("s", ckpt, "Town01", {"seed": 0}) == before
    payload["policy"]["inference_precision"] = "bf16"
    cfg.write_text(json.dumps(payload))
    assert fingerprint("s", ckpt, "Town01", {"seed": 0}) != before
    payload["policy"]["inference_precision"] = "fp16"
    cfg.write_text(json.dumps(payload))
    with pytest.raises(D2BCError, match=r"policy.inference_precision = 'fp16'.*one of"):
        load_policy(tmp_path / "p")


def test_a_sampling_policys_fingerprint_names_its_noise_stream(tmp_path):
    """Diffusion results of d2bc 0.1's noise stream (a draw per step) had the identity of the
    weights and settings alone; today's carry the policy's `sampling` label too, so a sweep
    folder of the earlier stream is refused, not mixed in."""
    from d2bc.evaluate.sweep import Checkpoint, fingerprint
    from d2bc.files import sha256_json
    from d2bc.policies.diffusion_bc import Diffusion2BCPolicy, DiffusionBCPolicy
    from d2bc.policies.io import weights_digest

    policy = trained_like("diffusion_bc")
    policy.config.inference_precision = "fp32"
    save_policy(policy, tmp_path / "p")
    ckpt = Checkpoint("Diffusion-BC", "run", 1, tmp_path / "p")
    identity = {"stage": "s", "town": "Town01", "weights": weights_digest(tmp_path / "p")}
    before = sha256_json({**identity, "settings": {"seed": 0}})
    today = sha256_json(
        {**identity, "sampling": DiffusionBCPolicy.sampling, "settings": {"seed": 0}}
    )
    assert fingerprint("s", ckpt, "Town01", {"seed": 0}) == today != before
    assert Diffusion2BCPolicy.sampling == DiffusionBCPolicy.sampling != ""


def test_an_evaluation_can_replace_the_saved_inference_precision(tmp_path):
    """`--inference-precision`: the loaded policy runs at it, and sweep results carry the
    identity of the policy as if it had been saved that way (never mixed with the other)."""
    from d2bc.evaluate.sweep import Checkpoint, fingerprint

    policy = trained_like("diffusion_bc")
    policy.config.inference_precision = "bf16"
    save_policy(policy, tmp_path / "bf16")
    policy.config.inference_precision = "fp32"
    save_policy(policy, tmp_path / "fp32")
    assert load_policy(tmp_path / "bf16", "cpu", "fp32").config.inference_precision == "fp32"
    assert load_policy(tmp_path / "bf16").config.inference_precision == "bf16"

    def key(folder: str, settings: dict) -> str:
        return fingerprint("s", Checkpoint("D", "run", 1, tmp_path / folder), "Town01", settings)

    as_fp32 = {"seed": 0, "inference_precision": "fp32"}
    assert key("bf16", as_fp32) == key("fp32", {"seed": 0})  # same weights, same precision
    assert key("bf16", as_fp32) != key("bf16", {"seed": 0})
    assert key("fp32", {"seed": 0, "inference_precision": "bf16"}) == key("bf16", {"seed": 0})
    with pytest.raises(D2BCError, match=r"--inference-precision 'fp16' is invalid.*one of"):
        load_policy(tmp_path / "bf16", "cpu", "fp16")


def test_an_evaluation_can_replace_the_saved_sampler(tmp_path):
    """`load_policy(sampler=...)`: the policy is built with the evaluation's sampler, the saved
    file unchanged, and a sampler the schedule cannot run is refused by its field."""
    policy = trained_like("diffusion_bc")
    save_policy(policy, tmp_path / "p")
    saved = (tmp_path / "p" / "config.json").read_text()
    ddim = load_policy(tmp_path / "p", sampler={"sampler": "ddim", "ddim_steps": 5})
    assert (ddim.config.diffusion.sampler, ddim.config.diffusion.ddim_steps) == ("ddim", 5)
    obs = torch.randint(0, 255, (1, 2, 16, 16), dtype=torch.uint8)
    generator = torch.Generator().manual_seed(0)
    assert torch.isfinite(ddim.act(obs, 4, generator)).all()
    assert load_policy(tmp_path / "p").config.diffusion == policy.config.diffusion
    assert (tmp_path / "p" / "config.json").read_text() == saved
    with pytest.raises(D2BCError, match=r"diffusion\.ddim_steps = 500 is invalid"):
        load_policy(tmp_path / "p", sampler={"sampler": "ddim", "ddim_steps": 500})


def test_an_evaluation_can_name_the_sampler_by_its_spelling(tmp_path):
    """`load_policy(sampler="euler-2")` replaces a flow policy's sampler; a diffusion sampler
    for a flow policy (or the reverse) and a misspelt one are refused by name."""
    save_policy(trained_like("flow_bc"), tmp_path / "flow")
    save_policy(trained_like("diffusion_bc"), tmp_path / "ddpm")
    save_policy(trained_like("mse_bc"), tmp_path / "mse")
    flow = load_policy(tmp_path / "flow", sampler="midpoint-2")
    assert (flow.config.flow.solver, flow.config.flow.steps) == ("midpoint", 2)
    assert flow.config.sampler_name == "midpoint-2"
    assert load_policy(tmp_path / "ddpm", sampler="ddim-5").config.sampler_name == "ddim-5"
    with pytest.raises(D2BCError, match=r"'ddim-5' is a diffusion sampler; a Flow-BC policy"):
        load_policy(tmp_path / "flow", sampler="ddim-5")
    with pytest.raises(D2BCError, match=r"'euler-4' is a flow sampler; a Diffusion-BC policy"):
        load_policy(tmp_path / "ddpm", sampler="euler-4")
    with pytest.raises(D2BCError, match=r"a MSE-BC policy samples nothing"):
        load_policy(tmp_path / "mse", sampler="euler-4")
    with pytest.raises(D2BCError, match=r"sampler 'euler4' is invalid: expected one of ddpm"):
        load_policy(tmp_path / "flow", sampler="euler4")
