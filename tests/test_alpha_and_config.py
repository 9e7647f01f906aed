"""alpha schedules (SPEC section 3) and configuration validation with useful messages."""

from __future__ import annotations

import math

import pytest

from d2bc.config import RunConfig
from d2bc.errors import D2BCError
from d2bc.experiments import run_preset as preset
from d2bc.policies import AlphaSchedule


def test_exponential_alpha_goes_from_one_to_one_hundredth():
    schedule = AlphaSchedule("exponential")
    assert schedule(0, 700) == pytest.approx(1.0)
    assert schedule(700, 700) == pytest.approx(0.01)
    k = math.log(100) / 700
    assert schedule(350, 700) == pytest.approx(math.exp(-k * 350))


def test_fixed_cosine_linear():
    assert AlphaSchedule("fixed", 0.3)(123, 300) == 0.3
    cos = AlphaSchedule("cosine", start=1.0, end=0.0)
    assert cos(0, 10) == pytest.approx(1.0) and cos(5, 10) == pytest.approx(0.5)
    assert cos(10, 10) == pytest.approx(0.0)
    lin = AlphaSchedule("linear", start=0.8, end=0.2)
    assert lin(5, 10) == pytest.approx(0.5)


def test_paper_presets_hold_spec_values():
    route = preset("carla-route/paper")
    assert route.policy.obs_shape == (4, 192, 192) and route.policy.feature_dim == 4608
    assert route.policy.diffusion.num_steps == 20
    assert (route.train.epochs, route.train.batch_size, route.train.lr) == (300, 32, 1e-4)
    assert route.train.alpha == AlphaSchedule("fixed", 0.3)
    free = preset("carla-free/paper")
    assert free.train.epochs == 700 and free.train.alpha.name == "exponential"
    assert free.train.eval_every == 10
    claw = preset("claw/paper")
    assert claw.policy.diffusion.num_steps == 50 and claw.train.epochs == 150
    assert claw.train.lr_schedule == "cosine"
    racing = preset("carracing/paper")
    assert racing.train.batch_size == 64 and racing.policy.action_dim == 3
    for name in ("carla-route/quick", "carla-free/quick", "claw/quick", "carracing/quick"):
        preset(name).validate()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        (
            "policy.kind=transformer_bc",
            "policy.kind = 'transformer_bc' is invalid: expected one of",
        ),
        ("train.epochs=-3", "train.epochs = -3 is invalid"),
        ("train.alpha.name=exponentail", "alpha.name = 'exponentail' is invalid"),
        ("train.alpha.update=batch", "train.alpha.update = 'batch' is invalid: expected one of"),
        ("train.lr_schedule=step", "train.lr_schedule = 'step' is invalid"),
        ("policy.diffusion.ddim_steps=50", "diffusion.ddim_steps = 50 is invalid"),
        ("train.nonsense=1", "unknown field 'nonsense'"),
        ("train.epochs", "expected section.field=value"),
    ],
)
def test_bad_values_are_rejected_with_a_message(override, message):
    with pytest.raises(D2BCError, match=message.replace("(", r"\(").replace(".", r"\.")):
        RunConfig().with_overrides([override]).validate()


def test_overrides_parse_json_and_round_trip():
    config = RunConfig().with_overrides(
        [
            "train.epochs=7",
            "policy.obs_shape=[4,64,64]",
            "train.alpha.name=cosine",
            "train.grad_clip=1.0",
        ]
    )
    assert config.train.epochs == 7 and config.policy.obs_shape == (4, 64, 64)
    assert RunConfig.from_dict(config.to_dict()) == config


def test_unknown_preset():
    with pytest.raises(D2BCError, match="preset 'claw/fast' is unknown"):
        preset("claw/fast")
