"""Save and load a policy as safetensors weights plus a readable JSON config (LeRobot-style).

policy_dir/
  config.json        kind, architecture, schedule, normaliser, observation spec
  model.safetensors  inference weights (Diffusion-2BC's auxiliary head excluded)
  ema.safetensors    the same tensors' exponential moving average, when trained with
                     train.ema_decay > 0: what `load_policy` loads (weights="ema") when present
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

import d2bc
from d2bc.errors import D2BCError
from d2bc.files import atomic_path, atomic_write_json, read_json, sha256_file
from d2bc.hardware import PRECISIONS, precision_name
from d2bc.policies.config import PolicyConfig, parse_sampler
from d2bc.policies.normalizer import ActionNormalizer
from d2bc.policies.observation import ObservationSpec

FORMAT = "d2bc-policy"
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"
WEIGHT_SETS = ("ema", "raw")  # ema: the moving average where saved, else the raw weights


def save_policy(
    policy,
    path: str | Path,
    metadata: dict[str, Any] | None = None,
    observation: ObservationSpec | None = None,
    ema: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write the inference artefact of `policy` into directory `path`.

    `observation` records how frames become the policy input, so that a rollout can build the
    same input from the environment; `ema` (the moving average of the inference tensors) is
    saved beside the raw weights.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    weights = policy.inference_state_dict()
    sets = [(WEIGHTS_FILE, weights)] + ([(EMA_FILE, {k: ema[k] for k in weights})] if ema else [])
    for name, state in sets:
        tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
        try:
            with atomic_path(path / name) as tmp:
                save_file(tensors, str(tmp), metadata={"format": FORMAT})
        except (SafetensorError, OSError) as exc:  # a full disk, a file-size limit, ...
            raise D2BCError(
                f"{path / name}: could not be written ({exc}); nothing of it was kept and "
                "earlier files are intact: free space, then run again (a training resumes "
                "with --resume)"
            ) from exc
    atomic_write_json(
        path / CONFIG_FILE,
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "d2bc_version": d2bc.__version__,
            "kind": policy.config.kind,
            "policy": policy.config.to_dict(),
            "normalizer": policy.normalizer.to_dict(),
            "observation": {
                "shape_chw": list(policy.config.obs_shape),
                "dtype": "uint8 in [0, 255] or float in [0, 1]",
                **(observation.to_dict() if observation else {}),
            },
            "action": {
                "names": list(policy.config.action_names),
                "low": list(policy.config.action_low),
                "high": list(policy.config.action_high),
            },
            "metadata": metadata or {},
        },
    )
    return path


def read_policy_config(path: str | Path) -> dict[str, Any]:
    """The parsed config.json of a saved policy, validated for format and version."""
    path = Path(path)
    config_path = path / CONFIG_FILE if path.is_dir() else path
    if not config_path.is_file():
        raise D2BCError(f"{config_path}: no saved policy here (missing {CONFIG_FILE})")
    payload = read_json(config_path, "saved policy's configuration")
    if not isinstance(payload, dict):
        raise D2BCError(f"{config_path}: expected a JSON object, got {type(payload).__name__}")
    if payload.get("format") != FORMAT:
        raise D2BCError(f"{config_path}: format is {payload.get('format')!r}, expected {FORMAT!r}")
    if payload.get("format_version") != FORMAT_VERSION:
        raise D2BCError(
            f"{config_path}: format_version {payload.get('format_version')!r} is not supported "
            f"(this d2bc reads {FORMAT_VERSION})"
        )
    for key in ("policy", "normalizer"):
        if key not in payload:
            raise D2BCError(f"{config_path}: missing field {key!r}")
    _check_normalizer(payload["normalizer"], config_path)
    return payload


def _check_normalizer(value: Any, source: Path) -> None:
    """The saved action range: {"low": [...], "high": [...]}, finite, low < high."""

    def numbers(entries: Any) -> bool:
        return (
            isinstance(entries, list)
            and bool(entries)
            and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in entries
            )
        )

    ok = isinstance(value, dict) and numbers(value.get("low")) and numbers(value.get("high"))
    if ok:
        ok = len(value["low"]) == len(value["high"]) and all(
            lo < hi for lo, hi in zip(value["low"], value["high"], strict=True)
        )
    if not ok:
        raise D2BCError(
            f'{source}: normalizer = {value!r} is invalid: expected {{"low": [...], "high": '
            "[...]}, finite numbers of equal length with low < high"
        )


def check_precision_override(value: str | None, option: str = "--inference-precision") -> None:
    """A command's precision override (`--inference-precision`, `--train-precision`): None
    (the saved or preset one) or one of PRECISIONS."""
    if value is not None and value not in PRECISIONS:
        raise D2BCError(f"{option} {value!r} is invalid: expected one of {list(PRECISIONS)}")


def with_sampler(
    config: PolicyConfig, sampler: str | Mapping[str, Any], source: Path
) -> PolicyConfig:
    """`config` with its sampler replaced (a spelling, or fields of `policy.diffusion`),
    checked: a sampler of the other family, or one its schedule cannot run, is refused."""
    from d2bc.policies.registry import policy_class  # the registry's policies import this module

    family, fields = parse_sampler(sampler) if isinstance(sampler, str) else ("diffusion", sampler)
    own = policy_class(config.kind)
    if own.sampler_family != family:
        takes = f"takes {own.sampler_family} samplers" if own.sampler_family else "samples nothing"
        raise D2BCError(f"{source}: sampler {sampler!r} is a {family} sampler; a {own.name} "
                        f"policy {takes}")  # fmt: skip
    config = dataclasses.replace(config)
    setattr(config, family, dataclasses.replace(getattr(config, family), **fields))
    config.validate()
    return config


def load_policy(
    path: str | Path,
    device: str | torch.device = "cpu",
    inference_precision: str | None = None,
    weights: str = "ema",
    sampler: str | Mapping[str, Any] | None = None,
):
    """Load a saved policy, ready for `act`, in eval mode; `inference_precision` replaces the
    saved one (an evaluation's `--inference-precision`); `sampler` replaces the sampler, by
    its spelling ("ddim-10", "euler-4": `parse_sampler`) or as fields of `policy.diffusion`
    (e.g. {"sampler": "ddim", "ddim_steps": 10}); `weights="raw"` loads the raw weights of a
    policy that also holds their moving average (which `"ema"` prefers)."""
    from d2bc.policies import build_policy  # the registry imports this module

    check_precision_override(inference_precision)
    path = Path(path)
    directory = path if path.is_dir() else path.parent
    if not (directory / WEIGHTS_FILE).is_file() and (directory / "policy" / WEIGHTS_FILE).is_file():
        directory = directory / "policy"  # a finished run folder (`runs.RunDir`): its policy
    payload = read_policy_config(directory)
    config = _saved_policy_config(directory, payload)
    if inference_precision is not None:
        config.inference_precision = inference_precision
    if sampler:
        config = with_sampler(config, sampler, directory)
    normalizer = ActionNormalizer(payload["normalizer"]["low"], payload["normalizer"]["high"])
    policy = build_policy(config, normalizer, for_inference=True)
    weights_path = weights_file(directory, weights)
    if not weights_path.is_file():
        raise D2BCError(f"{weights_path}: missing weights file")
    try:
        state = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise D2BCError(
            f"{weights_path}: unreadable or truncated safetensors file ({exc})"
        ) from exc
    load_state_checked(policy, state, weights_path)
    if {"frame_stack", "grayscale"} <= set(payload.get("observation") or {}):
        policy.observation = ObservationSpec.from_saved(payload["observation"], str(directory))
    return policy.to(device).eval()


def load_state_checked(
    module: torch.nn.Module, state: dict[str, torch.Tensor], source: Path
) -> None:
    """load_state_dict with an error that names the file and the mismatching tensors."""
    own = module.state_dict()
    foreign = sorted(k for k, v in state.items() if not isinstance(v, torch.Tensor))
    if foreign:
        raise D2BCError(f"{source}: weights {foreign[:5]} are not tensors")
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own.keys() & state.keys()
        if own[k].shape != state[k].shape
    ]
    dtypes = [
        f"{k}: file {state[k].dtype} vs model {own[k].dtype}"
        for k in own.keys() & state.keys()
        if own[k].dtype != state[k].dtype
    ]
    shapes += dtypes
    if missing or unexpected or shapes:
        details = []
        if missing:
            details.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            details.append(f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if shapes:
            details.append(f"shape or dtype mismatch {shapes[:5]}")
        raise D2BCError(f"{source}: weights do not match the config: {'; '.join(details)}")
    broken = [k for k, v in state.items() if v.is_floating_point() and not v.isfinite().all()]
    if broken:
        raise D2BCError(
            f"{source}: non-finite weights (NaN or inf) in {broken[:5]}"
            f"{' ...' if len(broken) > 5 else ''}: the file is damaged, or the run diverged"
        )
    module.load_state_dict(state)


def weights_file(directory: Path, weights: str = "ema") -> Path:
    """The weights file `load_policy` reads: the moving average where saved (unless "raw")."""
    if weights not in WEIGHT_SETS:
        raise D2BCError(f"weights {weights!r} is invalid: expected one of {WEIGHT_SETS}")
    ema = directory / EMA_FILE
    return ema if weights == "ema" and ema.is_file() else directory / WEIGHTS_FILE


def weights_digest(path: str | Path) -> str:
    """sha256 of the weights a saved policy is evaluated with (`weights_file`): what
    identifies a checkpoint's results."""
    path = Path(path)
    weights = weights_file(path if path.is_dir() else path.parent)
    if not weights.is_file():
        raise D2BCError(f"{weights}: missing weights file")
    return sha256_file(weights)


def _saved_policy_config(directory: Path, payload: dict[str, Any]) -> PolicyConfig:
    """The saved architecture, complete (a field added later takes what its absence meant)."""
    return PolicyConfig.from_dict(
        payload["policy"], f"{directory / CONFIG_FILE}: policy", complete=True
    )


def saved_config(path: str | Path) -> PolicyConfig:
    """The saved configuration of the policy at `path` (its folder or a file in it)."""
    directory = Path(path) if Path(path).is_dir() else Path(path).parent
    return _saved_policy_config(directory, read_policy_config(directory))


def inference_precision(path: str | Path, device: torch.device, override: str | None = None) -> str:
    """The precision ("fp32" or "bf16") of a saved policy's encoder in `act` on `device`, or of
    `override` in its place."""
    if override is not None:
        check_precision_override(override)
        return precision_name(override, device)
    return precision_name(saved_config(path).inference_precision, device)


def results_identity(
    path: str | Path, device: torch.device, override: str | None = None
) -> dict[str, str]:
    """What of a saved policy decides its results, for fingerprints: the weights' digest, the
    inference precision (the saved one, or `override`) where it is not fp32 (fp32 results
    keep their earlier identity: the same weights in fp32 give the same results), and the
    policy class's `sampling` label where it has one (a sampling policy's noise stream)."""
    from d2bc.policies.registry import policy_class  # the registry's policies import this module

    check_precision_override(override)
    config = saved_config(path)  # read once, for the precision and the class
    identity = {"weights": weights_digest(path)}
    if (precision := precision_name(override or config.inference_precision, device)) != "fp32":
        identity["inference_precision"] = precision
    if sampling := policy_class(config.kind).sampling:
        identity["sampling"] = sampling
    return identity


def read_observation_spec(path: str | Path) -> ObservationSpec:
    """How a saved policy's input is built from environment frames."""
    directory = Path(path) if Path(path).is_dir() else Path(path).parent
    payload = read_policy_config(directory)
    return ObservationSpec.from_saved(payload.get("observation"), str(directory / CONFIG_FILE))


def check_policy_fits(path: str | Path, env_ids: tuple[str, ...], task: str) -> None:
    """Refuse a policy trained for another environment before any rollout: its recorded
    environment (the training store's env_id) must be one that `task` evaluates."""
    env_id = read_observation_spec(path).env_id
    if env_id is not None and env_id not in env_ids:
        raise D2BCError(
            f"{path}: a policy trained on {env_id!r}; {task} evaluates policies of "
            f"{', '.join(map(repr, env_ids))}"
        )


def check_weights_header(weights: Path) -> None:
    """Cheap damage check: the safetensors header must parse and cover the whole file."""
    from safetensors import safe_open

    if not weights.is_file():
        raise D2BCError(f"{weights}: missing weights file")
    try:
        with safe_open(str(weights), "pt"):
            pass
    except (SafetensorError, OSError) as exc:
        raise D2BCError(f"{weights}: unreadable or truncated safetensors file ({exc})") from exc
