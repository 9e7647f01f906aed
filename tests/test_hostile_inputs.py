"""Bad input through the real command line, one subprocess per case: each must exit 2 with a
one-line message that names the problem, before any work starts (no traceback, nothing
accepted silently). The table is the issue's list of what a hostile user tried."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from conftest import find_driving_data, make_store, tiny_policy_config
from d2bc.config import DataConfig, RunConfig, TrainConfig
from d2bc.train import train


@dataclass(frozen=True)
class Case:
    name: str
    argv: Callable[[Path, Path], list[str]]  # (fixtures, scratch folder) -> arguments
    message: str  # must appear in the one error line
    needs_maps: bool = False
    env: tuple[tuple[str, str], ...] = ()  # environment variables of the command


def _tiny_config(store: Path) -> RunConfig:
    return RunConfig(
        policy=tiny_policy_config("mse_bc", channels=2),
        data=DataConfig(store=str(store), frame_stack=2),
        train=TrainConfig(epochs=2, batch_size=4, lr=1e-3, checkpoint_every=1, device="cpu"),
    )


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory) -> Path:
    """A tiny store and a tiny finished run (of a non-driving, non-Claw environment)."""
    root = tmp_path_factory.mktemp("hostile")
    make_store(root / "store.zarr", episode_lengths=(6, 5, 7))
    train(_tiny_config(root / "store.zarr"), root / "run", progress=False)
    return root


def _copy_run(fx: Path, scratch: Path, edit: Callable[[Path], None] | None = None) -> str:
    run = scratch / "run"
    shutil.copytree(fx / "run", run)
    if edit:
        edit(run)
    return str(run)


def _edit_policy(change: Callable[[dict], None]) -> Callable[[Path], None]:
    def edit(run: Path) -> None:
        path = run / "policy" / "config.json"
        payload = json.loads(path.read_text())
        change(payload)
        path.write_text(json.dumps(payload))

    return edit


def _edit_weights(change: Callable[[dict], dict]) -> Callable[[Path], None]:
    def edit(run: Path) -> None:
        path = run / "policy" / "model.safetensors"
        save_file(change(load_file(str(path))), str(path))

    return edit


def _save_tensors(name: str, payload: dict) -> Callable[[Path], None]:
    def edit(run: Path) -> None:
        torch.save(payload, run / name)

    return edit


def _edit_config(change: Callable[[dict], None]) -> Callable[[Path], None]:
    def edit(run: Path) -> None:
        payload = json.loads((run / "config.json").read_text())
        change(payload)
        (run / "config.json").write_text(json.dumps(payload))

    return edit


def _write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def _store_without_chunk(fx: Path, scratch: Path) -> str:
    store = scratch / "store.zarr"
    shutil.copytree(fx / "store.zarr", store)
    (store / "data" / "obs" / "c" / "0" / "0" / "0").unlink()
    return str(store)


def _store_with_bad_chunk(fx: Path, scratch: Path) -> str:
    store = scratch / "store.zarr"
    shutil.copytree(fx / "store.zarr", store)
    _write(store / "data" / "action" / "c" / "0" / "0", b"garbage")
    return str(store)


def _store_edited(fx: Path, scratch: Path, edit: Callable[[Path], None]) -> str:
    store = scratch / "store.zarr"
    shutil.copytree(fx / "store.zarr", store)
    edit(store)
    return str(store)


def _action_out_of_bounds(store: Path) -> None:
    import zarr

    zarr.open_group(str(store), mode="r+")["data/action"][3] = 50.0


def _commit_record(value: object) -> Callable[[Path], None]:
    def edit(store: Path) -> None:
        payload = json.loads((store / "zarr.json").read_text())
        payload["attributes"]["committed"] = value
        (store / "zarr.json").write_text(json.dumps(payload))

    return edit


CLAW_HEADER = "method,run,data_fraction,mean_distance,mode_coverage,inside_rate,samples_per_scene"


def _results_dir(scratch: Path, name: str, text: str) -> str:
    _write(scratch / "out" / name, text.encode())
    return str(scratch / "out")


def _truncated_policy(fx: Path, scratch: Path) -> str:
    policy = scratch / "policy"
    shutil.copytree(fx / "run" / "policy", policy)
    weights = policy / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:500])
    return str(policy)


def _claw_out_with_scenes(scratch: Path, data: bytes | None) -> str:
    if data is not None:
        _write(scratch / "out" / "data" / "eval_scenes.npz", data)
    return str(scratch / "out")


def _claw_store_seed0(scratch: Path) -> str:
    from d2bc.envs.claw.dataset import collect_claw

    collect_claw(scratch / "out" / "data" / "train.zarr", 8, seed=0, progress=False)
    return str(scratch / "out")


def _train_on(store: str, scratch: Path) -> list[str]:
    return ["train", store, "--out", f"{scratch}/r", "--preset", "claw/quick", "--set",
            "data.frame_stack=2", "--epochs", "1"]  # fmt: skip


def _train(fx: Path, *extra: str) -> list[str]:
    return ["train", str(fx / "store.zarr"), "--preset", "claw/quick", *extra]


MAPS = find_driving_data()[0]


def _drive(scratch: Path, *extra: str) -> list[str]:
    return ["drive", "--data-dir", str(MAPS), "--out", str(scratch / "drive"), *extra]


CASES = [
    # ------------------------------------------------------------ configuration values
    Case("set-int-text", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.epochs=abc"),
         "train.epochs = 'abc' (str) is invalid: expected an integer"),
    Case("set-int-float", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.epochs=2.5"),
         "train.epochs = 2.5 (float) is invalid: expected an integer"),
    Case("set-float-string", lambda f, s: _train(f, "--out", f"{s}/r", "--set", 'train.lr="0.001"'),
         "train.lr = '0.001' (str) is invalid: expected a number"),
    Case("set-int-bool", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.batch_size=true"),
         "train.batch_size = True (bool) is invalid: expected an integer"),
    Case("set-batch-huge",
         lambda f, s: _train(f, "--out", f"{s}/r", "--set", f"train.batch_size={10**30}"),
         "train.batch_size = 1000000000000000000000000000000 is invalid: expected an integer "
         "from 1 to 1048576"),
    Case("store-twice",
         lambda f, s: _train(f, "--out", f"{s}/r", "--set", f"data.store={f / 'store.zarr'}"),
         "train: the store is given twice"),
    Case("set-tuple-length",
         lambda f, s: _train(f, "--out", f"{s}/r", "--set", "policy.encoder_channels=[8]"),
         "policy.encoder_channels = [8] is invalid: expected 2 entries"),
    Case("set-section-scalar", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train=3"),
         "override.train: expected a mapping for TrainConfig"),
    Case("set-unknown-field", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.lrate=1"),
         "unknown field 'lrate'"),
    Case("set-no-equals", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.lr"),
         "expected section.field=value"),
    Case("set-not-a-section", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "lr.x=1"),
         "'lr' is not a configuration section"),
    Case("epochs-zero", lambda f, s: _train(f, "--out", f"{s}/r", "--epochs", "0"),
         "argument --epochs: 0: expected a whole number >= 1"),
    Case("set-epochs-zero", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.epochs=0"),
         "train.epochs = 0 is invalid"),
    Case("fraction-range", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "data.fraction=1.5"),
         "data.fraction = 1.5 is invalid"),
    Case("device", lambda f, s: _train(f, "--out", f"{s}/r", "--device", "tpu"),
         "train.device = 'tpu' is invalid"),
    Case("alpha-name", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.alpha.name=x"),
         "alpha.name = 'x' is invalid"),
    Case("ddim-steps", lambda f, s: _train(f, "--out", f"{s}/r", "--set",
                                           "policy.diffusion.ddim_steps=500"),
         "diffusion.ddim_steps = 500 is invalid"),
    Case("train-no-preset", lambda f, s: ["train", str(f / "store.zarr"), "--out", f"{s}/r"],
         "--preset is required for a new run"),
    Case("set-obs-shape", lambda f, s: _train(f, "--out", f"{s}/r", "--set",
                                              "policy.obs_shape=[1,8,8]"),
         "--set policy.obs_shape: the policy's input comes from the store's frames"),
    Case("preset", lambda f, s: ["train", str(f / "store.zarr"), "--out", f"{s}/r", "--preset", "x"],
         "preset 'x' is unknown"),
    Case("policy-choice", lambda f, s: _train(f, "--out", f"{s}/r", "--policy", "gan"),
         "policy.kind = 'gan' is invalid: expected one of ('mse_bc', 'diffusion_bc'"),
    # ------------------------------------------------------------ numbers by rule (round 2)
    Case("set-width-negative",
         lambda f, s: _train(f, "--out", f"{s}/r", "--set", "policy.encoder_channels=[-8,16]"),
         "policy.encoder_channels[0] = -8 is invalid: expected an integer >= 0"),
    Case("set-width-zero",
         lambda f, s: _train(f, "--out", f"{s}/r", "--set", "policy.mse_hidden=[64,0]"),
         "policy.mse_hidden = [64, 0] is invalid: expected sizes >= 1"),
    Case("set-lr-infinite", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.lr=Infinity"),
         "train.lr = inf is invalid: expected a finite number"),
    Case("set-decay-nan",
         lambda f, s: _train(f, "--out", f"{s}/r", "--set", "train.weight_decay=NaN"),
         "train.weight_decay = nan is invalid: expected a finite number"),
    Case("seed-negative", lambda f, s: _train(f, "--out", f"{s}/r", "--seed", "-1"),
         "argument --seed: -1 is not a seed"),
    Case("seed-huge", lambda f, s: _train(f, "--out", f"{s}/r", "--seed", str(2**63)),
         "is not a seed: expected 0 to 2**63 - 1"),
    Case("teleop-episodes-negative",
         lambda f, s: ["teleop", "--out", f"{s}/t.zarr", "--episodes", "-3"],
         "argument --episodes: -3: expected a whole number >= 1"),
    Case("teleop-sdl-driver-empty", lambda f, s: ["teleop", "--out", f"{s}/t.zarr"],
         "SDL_VIDEODRIVER is '': unset it", env=(("SDL_VIDEODRIVER", ""),)),
    Case("probe-samples-zero", lambda f, s: ["probe", "carla-free", str(f / "run"), "--out",
                                             f"{s}/p", "--samples", "0"],
         "argument --samples: 0: expected a whole number >= 1"),
    Case("probe-window-negative", lambda f, s: ["probe", "carla-free", str(f / "run"), "--out",
                                                f"{s}/p", "--closed-loop", "--after-m", "-1"],
         "probe.after_m = -1.0: expected >= 0", needs_maps=True),
    Case("set-action-bounds",
         lambda f, s: _train(f, "--out", f"{s}/r", "--set", "policy.action_low=[-2]"),
         "--set policy.action_low: the action space comes from the store's spec"),
    Case("val-fraction-no-training",
         lambda f, s: [*_train_on(str(f / "store.zarr"), s), "--set", "data.val_fraction=0.9"],
         "data.val_fraction = 0.9 leaves no training episode"),
    # ------------------------------------------------------------ stores
    Case("store-missing", lambda f, s: ["train", f"{s}/none.zarr", "--out", f"{s}/r", "--preset",
                                        "claw/quick"],
         "none.zarr: no episode store here"),
    Case("store-not-zarr", lambda f, s: ["train", str(_write(s / "x.zarr" / "a", b"").parent),
                                         "--out", f"{s}/r", "--preset", "claw/quick"],
         "not a zarr episode store"),
    Case("store-shape", lambda f, s: _train(f, "--out", f"{s}/r", "--set", "policy.encoder_pool=8"),
         "policy.obs_shape = (1, 16, 16) is invalid: expected height and width of at least 32"),
    Case("train-bad-chunk", lambda f, s: _train_on(_store_with_bad_chunk(f, s), s),
         "data/action cannot be decoded"),
    Case("train-action-outside", lambda f, s: _train_on(_store_edited(
        f, s, _action_out_of_bounds), s), "action 'a0' at step 3 is 50: expected within"),
    Case("info-check-action-outside", lambda f, s: ["info", "--check", _store_edited(
        f, s, _action_out_of_bounds)], "action 'a0' at step 3 is 50: expected within"),
    Case("store-commit-record", lambda f, s: ["info", _store_edited(f, s, _commit_record("x"))],
         "committed = 'x' is invalid"),
    # ------------------------------------------------------------ results files
    Case("report-claw-header-only", lambda f, s: ["report", "claw", "--out", _results_dir(
        s, "results.csv", CLAW_HEADER + "\n")], "results.csv: holds no rows (header only)"),
    Case("report-claw-not-a-number", lambda f, s: ["report", "claw", "--out", _results_dir(
        s, "results.csv", CLAW_HEADER + "\nMSE-BC,r,1.0,far,0.5,0.1,8\n")],
         "line 2, mean_distance = 'far': expected a number"),
    Case("report-claw-short-row", lambda f, s: ["report", "claw", "--out", _results_dir(
        s, "results.csv", CLAW_HEADER + "\nMSE-BC,r,1.0\n")],
         "line 2 ends before column 'mean_distance'"),
    Case("report-claw-foreign-results", lambda f, s: ["report", "claw", "--out", _results_dir(
        s, "results.csv", "name,value\nx,1\n")],
         "no column(s) ['method', 'run', 'data_fraction'"),
    Case("report-carla-rollout-row", lambda f, s: ["report", "carla-free", "--out", _results_dir(
        s, "rollouts.jsonl", '{"stage": "sweep", "run": "r"}\n')],
         "rollouts.jsonl: line 1, method = None: expected a string"),
    Case("info-missing-chunk", lambda f, s: ["info", _store_without_chunk(f, s)],
         "data/obs is missing chunk file(s) ['c/0/0/0']"),
    Case("info-check-bad-chunk", lambda f, s: ["info", "--check", _store_with_bad_chunk(f, s)],
         "data/action rows 0..17 cannot be decoded"),
    Case("info-nothing", lambda f, s: ["info", f"{s}/nothing"], "no such file or folder"),
    Case("info-other-folder", lambda f, s: ["info", str(_write(s / "d" / "notes.txt", b"").parent)],
         "not an episode store, policy or run folder"),
    Case("info-truncated-weights", lambda f, s: ["info", _truncated_policy(f, s)],
         "unreadable or truncated safetensors file"),
    Case("info-bad-json", lambda f, s: ["info", str(_write(s / "p" / "config.json", b"{x").parent)],
         "config.json: not valid JSON"),
    # ------------------------------------------------------------ run folders and resume
    Case("resume-no-config", lambda f, s: ["train", "--resume", "--out", str(s)],
         "cannot resume, the run folder has no config.json"),
    Case("resume-bad-json",
         lambda f, s: ["train", "--resume", "--out",
                       _copy_run(f, s, lambda r: (r / "config.json").write_text("{oops"))],
         "config.json: not valid JSON"),
    Case("resume-missing-key",
         lambda f, s: ["train", "--resume", "--out",
                       _copy_run(f, s, _edit_config(lambda c: c["run"]["train"].pop("lr")))],
         "missing field(s) ['lr'] of TrainConfig"),
    Case("resume-unknown-key",
         lambda f, s: ["train", "--resume", "--out",
                       _copy_run(f, s, _edit_config(lambda c: c["run"]["train"].update(x=1)))],
         "unknown field(s) ['x'] for TrainConfig"),
    Case("resume-wrong-type",
         lambda f, s: ["train", "--resume", "--out",
                       _copy_run(f, s, _edit_config(lambda c: c["run"]["train"].update(lr="1")))],
         "train.lr = '1' (str) is invalid: expected a number"),
    Case("resumes-text",
         lambda f, s: ["train", "--resume", "--epochs", "3", "--out",
                       _copy_run(f, s, _edit_config(lambda c: c.update(resumes="x")))],
         "resumes = 'x' is invalid: expected a list"),
    Case("state-garbage",
         lambda f, s: ["train", "--resume", "--epochs", "3", "--out",
                       _copy_run(f, s, lambda r: _write(r / "trainer_state.pt", b"garbage"))],
         "trainer_state.pt: unreadable trainer state"),
    Case("state-foreign", lambda f, s: ["info", "--check", _copy_run(f, s, _save_tensors(
        "trainer_state.pt", {"model": {"w": 1}}))],
         "not a d2bc trainer state (missing ['optimizer', 'scheduler', 'epoch'])"),
    Case("state-other-model", lambda f, s: ["train", "--resume", "--epochs", "3", "--out",
                                            _copy_run(f, s, _save_tensors("trainer_state.pt", {
        "model": {"w": torch.zeros(3)}, "optimizer": {}, "scheduler": None, "epoch": 2}))],
         "trainer_state.pt: weights do not match the config: missing"),
    Case("policy-normalizer-empty", lambda f, s: ["info", "--check", _copy_run(
        f, s, _edit_policy(lambda c: c.update(normalizer={})))],
         "normalizer = {} is invalid"),
    Case("weights-nan", lambda f, s: ["info", "--check", _copy_run(f, s, _edit_weights(
        lambda w: {k: v.fill_(float("nan")) if v.is_floating_point() else v for k, v in w.items()}))],
         "non-finite weights (NaN or inf)"),
    Case("weights-int32", lambda f, s: ["info", "--check", _copy_run(f, s, _edit_weights(
        lambda w: {k: v.to(torch.int32) for k, v in w.items()}))],
         "file torch.int32 vs model torch.float32"),
    Case("resume-architecture",
         lambda f, s: ["train", "--resume", "--out", _copy_run(f, s), "--set",
                       "policy.embed_dim=64"],
         "--resume cannot change policy.embed_dim"),
    Case("resume-lr", lambda f, s: ["train", "--resume", "--out", _copy_run(f, s), "--set",
                                    "train.lr=0.5"],
         "--resume cannot change train.lr"),
    Case("resume-with-store", lambda f, s: ["train", str(f / "store.zarr"), "--resume", "--out",
                                            _copy_run(f, s)],
         "do not pass"),
    Case("resume-torn-metrics-middle",
         lambda f, s: ["train", "--resume", "--epochs", "3", "--out", _copy_run(
             f, s, lambda r: (r / "metrics.jsonl").write_text('{"epoch": 1\n{"epoch": 2}\n'))],
         "metrics.jsonl: line 1 is not a JSON object"),
    Case("resume-no-state",
         lambda f, s: ["train", "--resume", "--out",
                       _copy_run(f, s, lambda r: (r / "trainer_state.pt").unlink())],
         "nothing to resume from"),
    Case("run-folder-taken", lambda f, s: ["train", str(f / "store.zarr"), "--out", _copy_run(
        f, s, _edit_config(lambda c: c["run"]["train"].update(epochs=9))), "--preset",
        "claw/quick", "--set", "data.frame_stack=2",
        "--set", "data.grayscale=true"],
         "already holds a training run"),
    # ------------------------------------------------------------ evaluation
    Case("evaluate-missing-run", lambda f, s: ["evaluate", "carla-free", f"{s}/none", "--out",
                                               f"{s}/e"],
         "no such run folder"),
    Case("evaluate-empty-run", lambda f, s: ["evaluate", "carla-route", str(s), "--out", f"{s}/e"],
         "config.json: missing (expected a training run's configuration"),
    Case("evaluate-checkpoint", lambda f, s: ["evaluate", "carla-free",
                                              str(f / "run" / "checkpoints" / "epoch_0001"),
                                              "--out", f"{s}/e"],
         "is a saved policy, not a training run"),
    Case("probe-missing-epoch", lambda f, s: ["probe", "carla-free", str(f / "run"), "--epochs",
                                              "99", "--out", f"{s}/p"],
         "--epochs 99: no such checkpoint in "),
    Case("evaluate-foreign-policy", lambda f, s: ["evaluate", "carla-route", str(f / "run"),
                                                  "--out", f"{s}/e"],
         "a policy trained on 'test-v0'; evaluate carla-route evaluates policies of"),
    Case("evaluate-claw-no-scenes", lambda f, s: ["evaluate", "claw", str(f / "run"), "--out",
                                                  _claw_out_with_scenes(s, None)],
         "eval_scenes.npz: missing"),
    Case("evaluate-claw-garbage-scenes", lambda f, s: ["evaluate", "claw", str(f / "run"),
                                                       "--out", _claw_out_with_scenes(s, b"zz")],
         "eval_scenes.npz: not an evaluation-scene file"),
    Case("evaluate-claw-foreign-policy",
         lambda f, s: ["evaluate", "claw", str(f / "run"), "--out", _claw_out_with_scenes(
             s, (np.savez(s / "sc.npz", images=np.zeros((1, 4, 4, 3)), masks=np.zeros((1, 4, 4)),
                          labels=np.zeros((1, 4, 4)), shapes=np.array(["a"])),
                 (s / "sc.npz").read_bytes())[1])],
         "evaluate claw evaluates policies of 'd2bc/Claw-v1'"),
    Case("collect-other-seed", lambda f, s: ["collect", "claw", "--out", _claw_store_seed0(s),
                                             "--seed", "5"],
         "was collected with seed=0, not seed=5"),
    Case("reproduce-preset", lambda f, s: ["reproduce", "claw", "--preset", "huge", "--out", str(s)],
         "claw preset 'huge' is unknown"),
    Case("variants-of-no-variants-preset", lambda f, s: ["reproduce", "claw", "--variants",
                                                         "mse-bc", "--out", f"{s}/v"],
         "--variants: preset 'quick' of claw trains no variants"),
    Case("variants-unknown", lambda f, s: ["reproduce", "carla-free", "--preset", "quick-ablation",
                                           "--variants", "diffusion-3bc", "--out", f"{s}/v"],
         "--variants 'diffusion-3bc': not a variant of preset 'quick-ablation'; expected some of"),
    Case("experiment", lambda f, s: ["collect", "moon", "--out", str(s)],
         "experiment 'moon' is unknown"),
    Case("executor-not-for-claw", lambda f, s: ["reproduce", "claw", "--executor", "ray",
                                                "--out", f"{s}/c"],
         "--executor 'ray': claw evaluates with one of ['local']"),
    Case("workers-without-ray", lambda f, s: ["evaluate", "carla-free", str(f / "run"),
                                              "--workers", "2", "--out", f"{s}/e"],
         "--address and --workers are options of --executor ray"),
    Case("workers-zero", lambda f, s: ["reproduce", "carla-free", "--executor", "ray",
                                       "--workers", "0", "--out", f"{s}/e"],
         "argument --workers: 0: expected a whole number >= 1"),
    Case("nproc-zero", lambda f, s: ["train", str(f / "store.zarr"), "--nproc", "0", "--out",
                                     f"{s}/r", "--preset", "claw/quick", "--set", "data.frame_stack=2",
                                     "--set", "data.grayscale=true"],
         "argument --nproc: 0: expected a whole number >= 1"),
    # ------------------------------------------------------------ drive
    Case("drive-zero-steps", lambda f, s: _drive(s, "--max-steps", "0"),
         "argument --max-steps: 0: expected a whole number >= 1", needs_maps=True),
    Case("drive-negative-steps", lambda f, s: _drive(s, "--max-steps", "-5"),
         "argument --max-steps: -5: expected a whole number >= 1", needs_maps=True),
    Case("drive-out-file", lambda f, s: ["drive", "--out", str(_write(s / "taken.txt", b"x"))],
         "is a file; expected a folder"),
    Case("drive-route-text", lambda f, s: _drive(s, "--route", "leaderboard:abc"),
         "--route 'leaderboard:abc' is invalid", needs_maps=True),
    Case("drive-route-index", lambda f, s: _drive(s, "--route", "leaderboard:99"),
         "Town01 has 10 Leaderboard routes", needs_maps=True),
    Case("drive-policy-missing", lambda f, s: _drive(s, "--policy", f"{s}/none"),
         "no saved policy here", needs_maps=True),
    Case("drive-precision-expert", lambda f, s: _drive(s, "--inference-precision", "fp32"),
         "--inference-precision fp32: the PID expert has no network", needs_maps=True),
    Case("drive-policy-foreign", lambda f, s: _drive(s, "--policy", str(f / "run" / "policy")),
         "trained on 'test-v0', not on the driving BEV", needs_maps=True),
]  # fmt: skip


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_gets_one_clear_line_and_exit_2(case: Case, fixtures: Path, tmp_path: Path):
    if case.needs_maps and MAPS is None:
        pytest.skip(find_driving_data()[1])
    argv = case.argv(fixtures, tmp_path)
    before = sorted(str(p) for p in fixtures.rglob("*"))
    env = {**os.environ, "OMP_NUM_THREADS": "1", **dict(case.env)}
    result = subprocess.run(
        [sys.executable, "-m", "d2bc.cli", *argv], capture_output=True, text=True, env=env,
        timeout=300,
    )  # fmt: skip
    err = result.stderr.strip().splitlines()
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 2, (result.returncode, result.stdout[-500:], result.stderr)
    assert err and case.message in err[-1], err  # the last line is the one message
    assert sorted(str(p) for p in fixtures.rglob("*")) == before  # nothing written or lost


def test_the_table_is_long_enough():
    assert len(CASES) >= 40
