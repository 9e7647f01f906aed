"""Configuration users bring: --config FILE (JSON or TOML) for train and reproduce, --set on
reproduce, and the resolved configuration printed without training."""

from __future__ import annotations

import json
import sys

import pytest

from d2bc.cli import main
from d2bc.config import overrides_from_file
from d2bc.errors import D2BCError


def _printed(capsys, argv) -> dict:
    capsys.readouterr()
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_train_takes_a_config_file_that_set_overrides_and_prints_it(tmp_path, capsys):
    (tmp_path / "c.json").write_text(json.dumps(
        {"train": {"epochs": 50, "lr": 3e-4, "alpha": {"name": "cosine"}},
         "policy": {"diffusion": {"sampler": "ddim"}}}))  # fmt: skip
    base = [
        "train",
        "--preset",
        "claw/quick",
        "--print-config",
        "--config",
        str(tmp_path / "c.json"),
    ]
    got = _printed(capsys, base)
    assert (got["train"]["epochs"], got["train"]["lr"]) == (50, 3e-4)
    assert got["train"]["alpha"]["name"] == "cosine"
    assert got["policy"]["diffusion"]["sampler"] == "ddim"
    assert _printed(capsys, [*base, "--set", "train.epochs=7"])["train"]["epochs"] == 7
    assert not (tmp_path / "run").exists()  # printing trains nothing


@pytest.mark.skipif(sys.version_info < (3, 11), reason="tomllib is Python 3.11+")
def test_a_toml_config_file(tmp_path):
    (tmp_path / "c.toml").write_text('[train]\nepochs = 9\n[train.alpha]\nname = "fixed"\n')
    assert overrides_from_file(tmp_path / "c.toml") == [
        "train.epochs=9",
        'train.alpha.name="fixed"',
    ]


def test_bad_config_files_name_the_file_and_what_is_wrong(tmp_path):
    with pytest.raises(D2BCError, match="no such file"):
        overrides_from_file(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{train: }")
    with pytest.raises(D2BCError, match=r"bad\.json: not valid JSON"):
        overrides_from_file(tmp_path / "bad.json")
    (tmp_path / "flat.json").write_text('{"epochs": 3}')
    with pytest.raises(D2BCError, match="'epochs' is not inside a section"):
        overrides_from_file(tmp_path / "flat.json")
    (tmp_path / "typo.json").write_text('{"train": {"epochz": 3}}')
    assert main(["train", "--preset", "claw/quick", "--print-config", "--config",
                 str(tmp_path / "typo.json")]) == 2  # fmt: skip


def test_reproduce_takes_set_and_config_and_records_them(tmp_path, capsys):
    (tmp_path / "c.json").write_text('{"train": {"epochs": 4, "batch_size": 64}}')
    got = _printed(capsys, ["reproduce", "claw", "--preset", "quick", "--out", str(tmp_path / "o"),
                            "--config", str(tmp_path / "c.json"), "--set", "train.epochs=2",
                            "--print-config"])  # fmt: skip
    assert got["settings"]["overrides"] == ["train.epochs=4", "train.batch_size=64",
                                            "train.epochs=2"]  # fmt: skip
    assert (got["run"]["train"]["epochs"], got["run"]["train"]["batch_size"]) == (2, 64)
    assert not (tmp_path / "o").exists()
    assert main(["reproduce", "claw", "--out", str(tmp_path / "o"), "--set",
                 "policy.obs_shape=[1,2,3]"]) == 2  # fmt: skip
    assert not (tmp_path / "o").exists()


def test_print_config_shows_what_the_store_decides(tmp_path, capsys):
    """For an imported 7-D, 32x32 store, --print-config prints the store's input shape and
    action space, not the preset's placeholders (3 x 96 x 96, steer/throttle)."""
    import json

    from conftest import make_store
    from d2bc.cli import main

    store = make_store(tmp_path / "s.zarr", frame_shape=(32, 32), action_dim=7)
    assert main(["train", str(store.path), "--preset", "imported/quick", "--print-config"]) == 0
    policy = json.loads(capsys.readouterr().out)["policy"]
    assert policy["action_dim"] == 7 and list(policy["obs_shape"])[-2:] == [32, 32]
