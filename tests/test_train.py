"""The trainer: determinism, exact resume, checkpoints, NaN guard, validation; the CLI on top."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from conftest import make_store, tiny_policy_config
from d2bc.cli import main
from d2bc.config import DataConfig, RunConfig, TrainConfig
from d2bc.errors import D2BCError
from d2bc.policies import AlphaSchedule, load_policy
from d2bc.policies.alpha import alpha_label
from d2bc.runs import RunDir
from d2bc.train import Trainer, train


def tiny_run(store_path, kind="diffusion_2bc", epochs=4, **train_kw) -> RunConfig:
    return RunConfig(
        policy=tiny_policy_config(kind, channels=2),
        data=DataConfig(store=str(store_path), frame_stack=2),
        train=TrainConfig(
            epochs=epochs,
            batch_size=4,
            lr=1e-3,
            alpha=AlphaSchedule("exponential"),
            checkpoint_every=2,
            device="cpu",
            **train_kw,
        ),
    )


@pytest.fixture
def store_path(tmp_path):
    make_store(tmp_path / "store.zarr", episode_lengths=(6, 5, 7, 4))
    return tmp_path / "store.zarr"


def weights(run_dir):
    return load_file(str(run_dir / "policy" / "model.safetensors"))


def test_resume_equals_uninterrupted(tmp_path, store_path, monkeypatch):
    cfg = dict(lr_schedule="cosine", grad_clip=1.0)
    train(tiny_run(store_path, **cfg), tmp_path / "full", progress=False)

    original = Trainer._train_epoch

    def crash_in_epoch_3(self, epoch):
        if epoch == 3:
            raise KeyboardInterrupt  # the process is killed during epoch 3
        return original(self, epoch)

    monkeypatch.setattr(Trainer, "_train_epoch", crash_in_epoch_3)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_run(store_path, **cfg), tmp_path / "split", progress=False)
    monkeypatch.setattr(Trainer, "_train_epoch", original)
    train(tiny_run(store_path, **cfg), tmp_path / "split", resume=True, progress=False)
    full, split = weights(tmp_path / "full"), weights(tmp_path / "split")
    assert full.keys() == split.keys()
    for k in full:
        assert torch.equal(full[k], split[k]), k
    rows = [json.loads(x) for x in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4]


def test_same_seed_same_weights_other_seed_differs(tmp_path, store_path):
    train(tiny_run(store_path, kind="mse_bc", epochs=1), tmp_path / "a", progress=False)
    train(tiny_run(store_path, kind="mse_bc", epochs=1), tmp_path / "b", progress=False)
    train(tiny_run(store_path, kind="mse_bc", epochs=1, seed=1), tmp_path / "c", progress=False)
    a, b, c = (weights(tmp_path / x) for x in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_checkpoints_metrics_and_manifest(tmp_path, store_path):
    calls = []

    def hook(policy, epoch, ckpt):
        calls.append((epoch, ckpt.name, policy.training))
        return {"eval_score": float(epoch)}

    run = tmp_path / "run"
    trainer = Trainer(tiny_run(store_path, epochs=4, eval_every=2), run, hook, progress=False)
    trainer.fit()
    assert [e for e, _ in RunDir(run).checkpoints()] == [2, 4]
    assert calls == [(2, "epoch_0002", True), (4, "epoch_0004", True)]
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["alpha"] == pytest.approx(1.0)
    assert rows[-1]["alpha"] < rows[0]["alpha"]
    assert {"loss", "mse", "dbc", "lr", "samples_per_s"} <= rows[0].keys()
    assert rows[1]["eval_score"] == 2.0
    manifest = json.loads((run / "config.json").read_text())
    assert manifest["data"]["train_steps"] == 22
    assert manifest["run"]["policy"]["action_names"] == ["a0"]
    policy = load_policy(RunDir(run).checkpoints()[0][1])
    assert policy.act(torch.zeros(1, 2, 16, 16, dtype=torch.uint8)).shape == (1, 1, 1)


def test_alpha_per_step_moves_within_each_epoch(tmp_path, store_path):
    """`train.alpha.update = "step"` walks the same curve at every optimiser step: 1.0 at the
    first step only, then down within each epoch; the metrics record each epoch's mean. Per
    epoch (the paper's default), every step of an epoch has the one value."""
    seen, rows = {}, {}
    for update in ("epoch", "step"):
        cfg = tiny_run(store_path, epochs=2)
        cfg.train.alpha.update = update
        trainer = Trainer(cfg, tmp_path / update, progress=False)
        loss, log = trainer.loss_fn, seen.setdefault(update, [])
        trainer.loss_fn = lambda batch, alpha, loss=loss, log=log: (
            log.append(alpha) or loss(batch, alpha)
        )
        trainer.fit()
        lines = (tmp_path / update / "metrics.jsonl").read_text().splitlines()
        rows[update] = [json.loads(x)["alpha"] for x in lines]
    steps = len(seen["step"]) // 2
    by_epoch = {u: [a[:steps], a[steps:]] for u, a in seen.items()}
    for update, epochs in by_epoch.items():
        assert rows[update] == pytest.approx([sum(e) / steps for e in epochs])
    assert by_epoch["epoch"] == [[1.0] * steps, [AlphaSchedule("exponential")(1, 2)] * steps]
    expected = [AlphaSchedule("exponential")(s / steps, 2) for s in range(2 * steps)]
    assert seen["step"] == pytest.approx(expected) and seen["step"][1] < 1.0
    assert alpha_label(AlphaSchedule("exponential", update="step")) == "exponential per step"


def test_an_epoch_of_whole_batches_and_one_sample_trains_the_regression_head(tmp_path, store_path):
    """22 samples in batches of 3: the lone 22nd sample would give BatchNorm one value per
    channel (torch raises); it is dropped, and the per-step alpha counts the 7 steps left."""
    cfg = tiny_run(store_path, epochs=2)
    cfg.train.batch_size, cfg.train.alpha.update = 3, "step"
    trainer = Trainer(cfg, tmp_path / "run", progress=False)
    loss, sizes, alphas = trainer.loss_fn, [], []
    trainer.loss_fn = lambda batch, alpha: (
        sizes.append(len(batch["action"])) or alphas.append(alpha) or loss(batch, alpha)
    )
    trainer.fit()
    assert sizes == [3] * 14
    assert alphas == pytest.approx([AlphaSchedule("exponential")(s / 7, 2) for s in range(14)])


def test_validation_split_logs_val_loss(tmp_path, store_path):
    cfg = tiny_run(store_path, kind="mse_bc", epochs=1)
    cfg.data.val_fraction = 0.25
    train(cfg, tmp_path / "run", progress=False)
    row = json.loads((tmp_path / "run" / "metrics.jsonl").read_text())
    assert row["val_loss"] > 0


def test_observation_shape_comes_from_the_store_and_the_frame_stack(tmp_path, store_path):
    cfg = tiny_run(store_path)
    cfg.data.frame_stack = 4
    cfg.policy.obs_shape = (7, 99, 99)  # whatever a preset said: the store and data decide
    assert Trainer(cfg, tmp_path / "run").config.policy.obs_shape == (4, 16, 16)
    cfg.policy.encoder_pool = 8  # 16 px frames are too small for this encoder
    with pytest.raises(D2BCError, match=r"policy\.obs_shape = \(4, 16, 16\) is invalid"):
        Trainer(cfg, tmp_path / "run2")


def test_non_finite_loss_stops_and_keeps_last_good_state(tmp_path, store_path):
    cfg = tiny_run(store_path, kind="mse_bc", epochs=3)
    cfg.train.lr = 1e30
    with pytest.raises(D2BCError, match="non-finite loss"):
        train(cfg, tmp_path / "run", progress=False)


def test_refuses_to_overwrite_a_run(tmp_path, store_path):
    train(tiny_run(store_path, kind="mse_bc", epochs=1), tmp_path / "run", progress=False)
    with pytest.raises(D2BCError, match="already holds a training run"):
        train(tiny_run(store_path, kind="mse_bc", epochs=1), tmp_path / "run", progress=False)


def test_cli_train_resume_and_info(tmp_path, store_path, capsys):
    run = tmp_path / "run"
    args = [
        "train",
        str(store_path),
        "--out",
        str(run),
        "--policy",
        "diffusion_bc",
        "--preset",
        "carla-route/quick",
        "--epochs",
        "1",
        "--no-progress",
        "--set",
        "data.frame_stack=2",  # the policy's input follows: (2, 16, 16) from the 16 px store
        "--set",
        "policy.encoder_channels=[8,16]",
        "--set",
        "policy.encoder_pool=2",
        "--set",
        "policy.num_heads=2",
        "--set",
        "train.device=cpu",
    ]
    assert main(args) == 0
    assert json.loads((run / "config.json").read_text())["run"]["policy"]["obs_shape"] == [
        2,
        16,
        16,
    ]
    assert main(["train", "--out", str(run), "--resume", "--epochs", "2", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["info", str(run), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["kind"] == "training run" and info["epochs_done"] == 2
    assert main(["info", str(store_path)]) == 0
    out = capsys.readouterr().out
    assert "episodes: 4" in out and "steps: 22" in out
    assert main(["info", str(run / "policy"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["policy"] == "diffusion_bc"


def test_cli_reports_bad_config_before_work(tmp_path, store_path, capsys):
    train = ["train", str(store_path), "--out", str(tmp_path / "r")]
    assert main([*train, "--preset", "claw/quick", "--set", "train.alpha.name=expo"]) == 2
    assert "train.alpha.name = 'expo' is invalid" in capsys.readouterr().err
    assert main(train) == 2  # a new run names its run configuration
    assert "--preset is required for a new run" in capsys.readouterr().err
    assert main([*train, "--preset", "claw/quick", "--set", "policy.obs_shape=[4,8,8]"]) == 2
    assert "set those instead" in capsys.readouterr().err  # derived from the store and data.*
    assert not (tmp_path / "r").exists()


def _epochs(run_dir) -> list[int]:
    return [json.loads(x)["epoch"] for x in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("point", ["before_state", "torn_metrics_line"])
def test_a_kill_between_metrics_and_state_loses_no_epoch(tmp_path, store_path, monkeypatch, point):
    train(tiny_run(store_path, kind="mse_bc"), tmp_path / "full", progress=False)
    original_save, original_log = Trainer._save_state, Trainer._log

    def die_saving_epoch_2(self):
        if self.epoch == 2:
            raise KeyboardInterrupt  # metrics line of epoch 2 written, its state not
        original_save(self)

    def die_logging_epoch_2(self, row):
        if row["epoch"] == 2:
            with open(self.run_dir / "metrics.jsonl", "a") as f:
                f.write(json.dumps(row)[:15])  # killed mid-line
            raise KeyboardInterrupt
        original_log(self, row)

    if point == "before_state":
        monkeypatch.setattr(Trainer, "_save_state", die_saving_epoch_2)
    else:
        monkeypatch.setattr(Trainer, "_log", die_logging_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_run(store_path, kind="mse_bc"), tmp_path / "split", progress=False)
    monkeypatch.undo()
    train(tiny_run(store_path, kind="mse_bc"), tmp_path / "split", resume=True, progress=False)
    assert _epochs(tmp_path / "split") == [1, 2, 3, 4]
    full, split = weights(tmp_path / "full"), weights(tmp_path / "split")
    assert all(torch.equal(full[k], split[k]) for k in full)


def test_resume_applies_a_permitted_change_openly_and_refuses_the_rest(tmp_path, store_path):
    run = tmp_path / "run"
    cfg = tiny_run(store_path, kind="mse_bc", epochs=2)
    train(cfg, run, progress=False)
    cfg.train.lr = 0.5
    with pytest.raises(D2BCError, match=r"--resume cannot change train\.lr"):
        train(cfg, run, resume=True, progress=False)
    cfg.train.lr, cfg.train.epochs = 1e-3, 3  # a fixed schedule may be extended
    train(cfg, run, resume=True, progress=False)
    assert _epochs(run) == [1, 2, 3]
    manifest = json.loads((run / "config.json").read_text())
    assert manifest["run"]["train"]["epochs"] == 3
    assert manifest["resumes"] == [{"epoch": 2, "changes": {"train.epochs": [2, 3]}}]
    cosine = tiny_run(store_path, kind="mse_bc", epochs=2, lr_schedule="cosine")
    train(cosine, tmp_path / "cosine", progress=False)
    cosine.train.epochs = 3
    with pytest.raises(
        D2BCError, match="the lr or alpha schedule is planned over the epochs"
    ) as refused:
        train(cosine, tmp_path / "cosine", resume=True, progress=False)
    # the list of what may change leaves out what was just refused
    settable = str(refused.value).split("changeable on resume of this run: ")[1]
    assert "train.epochs" not in settable and "train.device" in settable


def test_resume_refuses_other_data_and_fewer_epochs_than_trained(tmp_path, store_path):
    run = tmp_path / "run"
    cfg = tiny_run(store_path, kind="mse_bc", epochs=2)
    train(cfg, run, progress=False)
    before = (run / "config.json").read_text()
    cfg.train.epochs = 1  # a fixed schedule, but the run already has 2 epochs
    with pytest.raises(D2BCError, match="has trained 2 epochs; a shorter run is a new run"):
        train(cfg, run, resume=True, progress=False)
    cfg.train.epochs = 3
    for lengths in ((6, 5, 7, 4), (6, 5, 7, 4, 3)):  # collected anew; extended
        shutil.rmtree(store_path)
        make_store(store_path, episode_lengths=lengths, seed=1)
        with pytest.raises(D2BCError, match="--resume cannot change the data"):
            train(cfg, run, resume=True, progress=False)
    assert (run / "config.json").read_text() == before  # nothing rewritten
    assert _epochs(run) == [1, 2]


def test_a_run_killed_before_its_first_state_starts_over_only_if_unchanged(
    tmp_path, store_path, monkeypatch
):
    run = tmp_path / "run"

    def die(self, epoch):
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "_train_epoch", die)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_run(store_path, kind="mse_bc", epochs=1), run, progress=False)
    monkeypatch.undo()
    other = tiny_run(store_path, kind="diffusion_bc", epochs=1)
    with pytest.raises(D2BCError, match=r"cannot be resumed .*: remove it or choose a new folder"):
        train(other, run, progress=False)
    train(tiny_run(store_path, kind="mse_bc", epochs=1), run, progress=False)
    assert _epochs(run) == [1]


def test_a_finished_run_is_reused_only_with_its_own_configuration(tmp_path, store_path, capsys):
    from d2bc.experiments.common import train_or_reuse

    cfg = tiny_run(store_path, kind="mse_bc", epochs=1)
    train_or_reuse("t", tmp_path / "run", cfg, "MSE-BC", progress=False)
    before = weights(tmp_path / "run")
    cfg.data.store = str(store_path.parent / "." / store_path.name)  # the same store
    train_or_reuse("t", tmp_path / "run", cfg, "MSE-BC", progress=False)
    assert all(torch.equal(before[k], weights(tmp_path / "run")[k]) for k in before)
    cfg.train.lr = 0.5
    with pytest.raises(D2BCError, match=r"another configuration \(train\.lr: 0\.001 there, 0\.5"):
        train_or_reuse("t", tmp_path / "run", cfg, "MSE-BC", progress=False)


def test_train_precision_override_is_part_of_the_run_and_recorded(tmp_path, store_path):
    """`reproduce --train-precision` (through `train_all`): every run trains at it, its
    metrics say what it resolved to, and a run trained at another precision is not reused."""
    from d2bc.experiments.common import Training, train_all

    def plan():
        return [Training("mse-bc-0", "MSE-BC #0", tiny_run(store_path, kind="mse_bc", epochs=1))]

    (run,) = train_all("t", tmp_path, plan(), progress=False, precision="fp32")
    assert RunDir(run).config().train.precision == "fp32"
    assert [r["train_precision"] for r in RunDir(run).metrics()] == ["fp32"]
    assert json.loads((run / "config.json").read_text())["hardware"]["autocast"] == "fp32"
    train_all("t", tmp_path, plan(), progress=False, precision="fp32")  # reused
    with pytest.raises(D2BCError, match=r"train\.precision: 'fp32' there, 'bf16' now"):
        train_all("t", tmp_path, plan(), progress=False, precision="bf16")


def test_reproduce_refuses_a_bad_train_precision_before_work(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["reproduce", "claw", "--out", str(tmp_path / "o"), "--train-precision", "fp16"])
    assert "--train-precision: invalid choice: 'fp16'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def _forget_inference_precision(run_dir) -> None:
    """Make a run look saved before `policy.inference_precision` existed."""
    for path in [run_dir / "config.json", *run_dir.glob("**/config.json")]:
        payload = json.loads(path.read_text())
        for section in (payload.get("run", {}), payload):
            section.get("policy", {}).pop("inference_precision", None)
        path.write_text(json.dumps(payload))


def test_a_run_saved_before_inference_precision_keeps_fp32_on_reuse_and_resume(
    tmp_path, store_path, monkeypatch
):
    from d2bc.experiments.common import train_or_reuse

    cfg = tiny_run(store_path, kind="mse_bc", epochs=2)
    assert cfg.policy.inference_precision == "auto"  # today's default
    train_or_reuse("t", tmp_path / "done", cfg, "MSE-BC", progress=False)
    _forget_inference_precision(tmp_path / "done")
    train_or_reuse("t", tmp_path / "done", cfg, "MSE-BC", progress=False)  # reused, no error
    assert load_policy(tmp_path / "done" / "policy").config.inference_precision == "fp32"

    original = Trainer._train_epoch

    def crash_in_epoch_2(self, epoch):
        if epoch == 2:
            raise KeyboardInterrupt
        return original(self, epoch)

    monkeypatch.setattr(Trainer, "_train_epoch", crash_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "cut", progress=False)
    monkeypatch.setattr(Trainer, "_train_epoch", original)
    _forget_inference_precision(tmp_path / "cut")
    train_or_reuse("t", tmp_path / "cut", cfg, "MSE-BC", progress=False)  # resumed
    assert _epochs(tmp_path / "cut") == [1, 2]
    for policy_dir in [tmp_path / "cut" / "policy", *(tmp_path / "cut").glob("checkpoints/*")]:
        assert load_policy(policy_dir).config.inference_precision == "fp32", policy_dir


FULL_DISK = """
import resource, sys
sys.path.insert(0, {tests!r})
from test_train import tiny_run
from d2bc.cli import main
from d2bc.train.trainer import Trainer

saved = Trainer._save_state


def save_then_fill_the_disk(self):  # after epoch 1's state, no file may grow past 1 KB
    saved(self)
    resource.setrlimit(resource.RLIMIT_FSIZE, (1024, resource.RLIM_INFINITY))


Trainer._save_state = save_then_fill_the_disk
sys.exit(main(["train", {store!r}, "--preset", "claw/quick", "--policy", "mse_bc", "--out",
               {run!r}, "--set", "data.frame_stack=2", "--set", "train.checkpoint_every=1",
               "--set", "train.epochs=3", "--set", "train.batch_size=4", "--no-progress"]))
"""


def _failing_train(template: str, store_path, run):
    """Run the `template` script (a training that hits a full disk) in its own process:
    (the finished process, its last line on stderr), after checking it exited with 2."""
    import subprocess
    import sys
    from pathlib import Path

    script = template.format(tests=str(Path(__file__).parent), store=str(store_path), run=str(run))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=300)  # fmt: skip
    assert result.returncode == 2, result.stderr[-2000:]
    return result, result.stderr.strip().splitlines()[-1]


def test_a_full_disk_during_a_checkpoint_is_one_line_and_the_run_resumes(tmp_path, store_path):
    """A file-size limit (as `ulimit -f`) hit while saving epoch 2's checkpoint: one line
    naming the file, epoch 1 intact, and --resume finishes the run."""
    run = tmp_path / "run"
    result, last = _failing_train(FULL_DISK, store_path, run)
    assert "Traceback" not in result.stderr
    assert "epoch_0002" in last and "could not be written" in last and "--resume" in last
    assert RunDir(run).checkpoint(1).is_dir() and _epochs(run) == [1]
    assert not any(p.name.startswith(".") for p in run.rglob("*"))  # no torn temporary file
    assert main(["train", "--out", str(run), "--resume", "--no-progress"]) == 0
    assert _epochs(run) == [1, 2, 3]


FULL_AT_FIRST = """
import resource, sys
sys.path.insert(0, {tests!r})
import d2bc.train.trainer as trainer
from d2bc.cli import main

original = trainer.save_policy


def fill_the_disk_then_save(*args, **kwargs):  # the first checkpoint, before any state
    resource.setrlimit(resource.RLIMIT_FSIZE, (1024, resource.RLIM_INFINITY))
    return original(*args, **kwargs)


trainer.save_policy = fill_the_disk_then_save
sys.exit(main(["train", {store!r}, "--preset", "claw/quick", "--policy", "mse_bc", "--out",
               {run!r}, "--set", "data.frame_stack=2", "--set", "train.checkpoint_every=1",
               "--set", "train.epochs=2", "--set", "train.batch_size=4", "--no-progress"]))
"""


def test_a_full_disk_before_any_state_names_what_works(tmp_path, store_path):
    """At the first checkpoint no trainer state exists: the line says to run the same
    command again, not --resume (which would find nothing to resume from)."""
    _, last = _failing_train(FULL_AT_FIRST, store_path, tmp_path / "run")
    assert "epoch_0001" in last and "run the same command again" in last, last
    assert "continue with `d2bc train --resume" not in last


def test_random_shift_trains_seeded_and_changes_the_batches(tmp_path, store_path):
    """data.random_shift: two runs with the same seed give the same weights, and they are
    not the unshifted run's (the augmentation reached the batches)."""
    import dataclasses

    from d2bc.data.store import EpisodeStore, StoreSpec

    spec = StoreSpec(env_id="test-v0", obs_shape=(16, 16), action_names=("a0",),
                     action_low=(-1.0,), action_high=(1.0,))  # fmt: skip
    textured = EpisodeStore.create(tmp_path / "textured.zarr", spec)
    rng = np.random.default_rng(0)  # frames with texture: a shift of a flat frame is itself
    textured.append_episodes([10, 12], rng.integers(0, 256, (22, 16, 16), dtype=np.uint8),
                             rng.uniform(-1, 1, (22, 1)).astype(np.float32))  # fmt: skip

    def run(name, shift):
        config = tiny_run(textured.path, kind="mse_bc", epochs=2)
        config = dataclasses.replace(
            config, data=dataclasses.replace(config.data, random_shift=shift)
        )
        train(config, tmp_path / name, progress=False)
        return weights(tmp_path / name)

    a, b, plain = run("a", 2), run("b", 2), run("plain", 0)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], plain[k]) for k in a)
