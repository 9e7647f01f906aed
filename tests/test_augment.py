"""Random-shift augmentation: seeded, a shift of the whole stack, off in every preset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from d2bc.data.augment import random_shift


def test_a_shift_is_a_window_of_the_edge_padded_stack_and_seeded():
    obs = torch.randint(
        0, 256, (6, 4, 16, 16), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    a = random_shift(obs, 3, torch.Generator().manual_seed(5))
    b = random_shift(obs, 3, torch.Generator().manual_seed(5))
    c = random_shift(obs, 3, torch.Generator().manual_seed(6))
    assert a.dtype == torch.uint8 and a.shape == obs.shape
    assert torch.equal(a, b) and not torch.equal(a, c)
    padded = np.pad(obs.numpy(), ((0, 0), (0, 0), (3, 3), (3, 3)), mode="edge")
    for i in range(len(obs)):  # each sample is some 16 x 16 window of its padded stack
        windows = [(y, x) for y in range(7) for x in range(7)
                   if np.array_equal(padded[i, :, y:y + 16, x:x + 16], a[i].numpy())]  # fmt: skip
        assert windows, i
    assert not all(torch.equal(a[i], obs[i]) for i in range(len(obs)))  # some moved
    assert torch.equal(random_shift(obs, 0, torch.Generator()), obs)


def test_augmentation_is_off_in_every_preset():
    """Every run configuration the presets train keeps the paper's training unchanged."""
    from d2bc.experiments import run_presets

    for name, make in run_presets().items():
        assert make().data.random_shift == 0, name


def test_a_negative_shift_is_refused_by_name():
    from d2bc.config import DataConfig
    from d2bc.errors import D2BCError

    with pytest.raises(D2BCError, match=r"data\.random_shift"):
        DataConfig(random_shift=-1).validate()
