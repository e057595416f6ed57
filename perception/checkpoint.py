"""Tracker checkpoints: weights plus the ModelConfig that built them, loadable without executing
pickled code (DESIGN.md §5).

File = `torch.save` of a plain dict {"format", "version", "config" (JSON text), "meta" (JSON text),
"state_dict" (name -> tensor)}, read back with `torch.load(..., weights_only=True)`, which only
rebuilds tensors and plain containers. The confidence calibration (perception/calibration.py) is
plain JSON under meta["calibration"]; a checkpoint without one loads with identity calibration. A file that is not such a dict, is truncated, or whose weights
do not fit the architecture its config describes raises DataError naming the file.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from needle.config import validate
from needle.errors import ConfigError, DataError, UserError
from needle.perception.model import MambaXCTrack, ModelConfig, build_model

FORMAT = "needle-mambaxctrack"
VERSION = 1


def save_checkpoint(path: str | Path, model: MambaXCTrack, meta: dict[str, Any] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": model.config.model_dump_json(),
        "meta": json.dumps(meta or {}),
        "state_dict": {name: tensor.detach().cpu().contiguous() for name, tensor in model.state_dict().items()},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)            # never leave a half-written checkpoint under the real name
    return path


def read_checkpoint(path: str | Path) -> tuple[ModelConfig, dict[str, torch.Tensor], dict[str, Any]]:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"checkpoint {path}: file not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, not a torch file, or a pickle asking for code
        raise DataError(f"checkpoint {path}: cannot be read as a weights-only torch file "
                        f"(truncated or not a checkpoint: {type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DataError(f"checkpoint {path}: not a {FORMAT} checkpoint (missing format tag)")
    if payload.get("version") != VERSION:
        raise DataError(f"checkpoint {path}: format version {payload.get('version')!r}, this build reads {VERSION}")
    try:
        stored = json.loads(payload["config"])
        if isinstance(stored, dict):
            # saved before SSMX-Corr had a layout switch: those weights learned the per-submap scan
            stored.setdefault("xcorr_scan", "per_submap")
        config = validate(ModelConfig, stored, source=f"checkpoint {path} config")
        meta = json.loads(payload.get("meta") or "{}")
    except (KeyError, TypeError, json.JSONDecodeError, ConfigError) as exc:
        raise DataError(f"checkpoint {path}: bad model config ({exc})") from None
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DataError(f"checkpoint {path}: state_dict missing or not a dict of tensors")
    return config, state, meta


def load_model(path: str | Path, config_override: dict[str, Any] | None = None) -> tuple[MambaXCTrack, dict]:
    """Build the model a checkpoint describes and load its weights (eval mode). `config_override` may
    change fields that do not affect weights (e.g. scan_backend)."""
    config, state, meta = read_checkpoint(path)
    if config_override:
        config = validate(ModelConfig, {**config.model_dump(), **config_override}, source="config override")
    model = build_model(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
    if missing or unexpected or wrong:
        detail = "; ".join(part for part in (
            f"missing {len(missing)} (e.g. {missing[0]})" if missing else "",
            f"unexpected {len(unexpected)} (e.g. {unexpected[0]})" if unexpected else "",
            f"shape mismatch {len(wrong)} (e.g. {wrong[0]}: file {tuple(state[wrong[0]].shape)} vs "
            f"model {tuple(expected[wrong[0]].shape)})" if wrong else "") if part)
        raise DataError(f"checkpoint {path}: weights do not fit the '{config.name}' architecture: {detail}")
    model.load_state_dict(state, strict=True)
    return model.eval(), meta


CALIBRATION_KEY = "calibration"


def stored_calibration(meta: dict[str, Any], path: str | Path, warn: bool = False):
    """The calibration a checkpoint's meta holds; identity (raw confidence) for one without, with a
    warning when `warn` so that nobody reads raw scores as probabilities unknowingly."""
    from needle.perception.calibration import IDENTITY, Calibration

    data = meta.get(CALIBRATION_KEY)
    if data is None:
        if warn:
            import warnings
            warnings.warn(f"checkpoint {path} has no confidence calibration: confidence is the raw score-map "
                          "peak and the tracker's thresholds apply to it; run `needle calibrate`", UserWarning,
                          stacklevel=3)
        return IDENTITY
    try:
        return Calibration.from_json(data, source=f"checkpoint {path} calibration")
    except ConfigError as exc:
        raise DataError(f"checkpoint {path}: bad calibration ({exc})") from None


def write_calibration(source: str | Path, out: str | Path, calibration) -> Path:
    """Copy checkpoint `source` to `out` with `calibration` in its meta; weights, config and every other
    field are copied unchanged. `out` may be `source` (the file is replaced atomically)."""
    read_checkpoint(source)                          # the same checks as loading
    payload = torch.load(Path(source), map_location="cpu", weights_only=True)
    meta = json.loads(payload.get("meta") or "{}")
    meta[CALIBRATION_KEY] = calibration.to_json()
    payload["meta"] = json.dumps(meta)
    out = Path(out)
    if out.is_dir():
        raise UserError(f"--out {out}: is a folder; give the new checkpoint's file name")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(out)
    return out
