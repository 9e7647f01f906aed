"""The weights' moving average: diffusers' EMAModel as the oracle, saved beside the raw weights,
loaded for evaluation, and resumed exactly."""

from __future__ import annotations

import hashlib

import pytest
import torch
from torch import nn

from conftest import make_store
from d2bc.errors import D2BCError
from d2bc.policies import load_policy
from d2bc.policies.io import EMA_FILE, WEIGHTS_FILE, weights_digest
from d2bc.train import train
from d2bc.train.ema import WeightAverage
from d2bc.train.trainer import Trainer
from test_train import tiny_run


@pytest.fixture
def store_path(tmp_path):
    make_store(tmp_path / "store.zarr", episode_lengths=(6, 5, 7, 4))
    return tmp_path / "store.zarr"


def test_matches_diffusers_ema_model_with_its_default_warm_up():
    from diffusers.training_utils import EMAModel

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 2))
    ours = WeightAverage(net, decay=0.7)
    theirs = EMAModel(net.parameters(), decay=0.7, use_ema_warmup=False, foreach=False)
    for _ in range(25):
        with torch.no_grad():
            for p in net.parameters():
                p.add_(torch.randn_like(p))
        net(torch.randn(8, 3))  # moves the BatchNorm statistics: copied, not averaged
        ours.update(net)
        theirs.step(net.parameters())
    names = [n for n, _ in net.named_parameters()]
    for name, shadow in zip(names, theirs.shadow_params, strict=True):
        torch.testing.assert_close(ours.shadow[name], shadow, rtol=1e-6, atol=1e-6)
    assert ours.current_decay() == pytest.approx(0.7)  # the warm-up reached the decay
    torch.testing.assert_close(ours.shadow["1.running_mean"], net[1].running_mean)


def test_checkpoints_hold_both_weight_sets_and_resume_continues_the_average(store_path, tmp_path):
    config = tiny_run(store_path, epochs=2, ema_decay=0.9)
    whole = tmp_path / "whole"
    train(config, whole, progress=False)
    for folder in (whole / "checkpoints" / "epoch_0002", whole / "policy"):
        assert (folder / WEIGHTS_FILE).is_file() and (folder / EMA_FILE).is_file()
    raw = load_policy(whole / "policy", weights="raw").state_dict()
    ema = load_policy(whole / "policy").state_dict()  # the average, by default
    assert any(not torch.equal(raw[k], ema[k]) for k in raw)
    ema_bytes = (whole / "policy" / EMA_FILE).read_bytes()
    assert ema_bytes != (whole / "policy" / WEIGHTS_FILE).read_bytes()
    assert weights_digest(whole / "policy") == hashlib.sha256(ema_bytes).hexdigest()
    # Killed during epoch 2 and resumed: bit for bit the same average as the whole run.
    half = tmp_path / "half"
    original = Trainer._train_epoch

    def crash_in_epoch_2(self, epoch):
        if epoch == 2:
            raise KeyboardInterrupt
        return original(self, epoch)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Trainer, "_train_epoch", crash_in_epoch_2)
        with pytest.raises(KeyboardInterrupt):
            train(config, half, progress=False)
    train(config, half, resume=True, progress=False)
    assert (half / "policy" / EMA_FILE).read_bytes() == (whole / "policy" / EMA_FILE).read_bytes()
    with pytest.raises(D2BCError, match=r"train\.ema_decay"):
        tiny_run(store_path, epochs=1, ema_decay=1.0).validate()
