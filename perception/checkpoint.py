"""Tracker checkpoints: weights plus the ModelConfig that built them, loadable without executing
pickled code (docs/ARCHITECTURE.md, "Formats").

File = `torch.save` of a plain dict {"format", "version", "config" (JSON text), "meta" (JSON text),
"state_dict" (name -> tensor)}, read back with `torch.load(..., weights_only=True)`, which only
rebuilds tensors and plain containers. The confidence calibration (perception/calibration.py) is
plain JSON under meta["calibration"]; a checkpoint without one loads with identity calibration. A file that is not such a dict, is truncated, or whose weights
do not fit the architecture its config describes raises DataError naming the file.

Integrity: "digest" is the SHA-256 of the config text and of every tensor (name, dtype, shape, bytes),
written by `save_checkpoint` and checked on load, so a file damaged in place (which torch still reads)
is refused instead of tracking badly. Weights holding NaN or infinity are refused. The architecture is
built on torch's "meta" device (no memory) and compared with the file's tensors before the real model
is allocated, so a small file whose config asks for a huge model costs nothing. A checkpoint saved
before digests existed loads with a warning; after checking it is the file you trust, add its digest
(weights, config and meta unchanged) with

    python -m needle.perception.checkpoint stamp FILE [FILE ...]
"""
from __future__ import annotations

import hashlib
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import torch

from needle.config import validate
from needle.errors import ConfigError, DataError, UserError
from needle.perception.model import MambaXCTrack, ModelConfig, build_model

FORMAT = "needle-mambaxctrack"
VERSION = 1                  # "digest" is an added key: files with it still read in builds without it
DIGEST = "sha256"


# Upper bounds on the sizes a checkpoint's config may ask for, checked before anything is built: 8x
# the paper preset (dim 128, heads 4, search 384 px, T 60) and above every variant. Without them a
# small file could ask for a model that takes minutes and gigabytes to build or to run.
CONFIG_LIMITS = {"dim": 1024, "expand": 8, "heads": 32, "state": 256, "dt_rank": 1024, "search_size": 1536,
                 "template_size": 768, "motion_length": 1024, "motion_token_stride": 1024, "head_channels": 1024,
                 "in_channels": 16, "lite_widths": 1024}


def check_config_size(config: ModelConfig, source: str) -> ModelConfig:
    for key, limit in CONFIG_LIMITS.items():
        value = getattr(config, key)
        if value is not None and max(value if isinstance(value, tuple) else (value,)) > limit:
            raise DataError(f"{source}: config asks for {key} = {value}, above the largest this build "
                            f"loads ({limit}); not a model this project trains")
    return config


class MissingDigestWarning(UserWarning):
    """A checkpoint saved before digests: it loads, but damage to its weights would go unnoticed."""


def tensor_digest(config_text: str, state: dict[str, torch.Tensor]) -> str:
    """SHA-256 of the config text and every tensor's name, dtype, shape and bytes, in name order."""
    digest = hashlib.sha256(config_text.encode("utf-8"))
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"\0{name}\0{tensor.dtype}\0{tuple(tensor.shape)}\0".encode("utf-8"))
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return f"{DIGEST}:{digest.hexdigest()}"


def _save_payload(payload: dict, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)            # never leave a half-written checkpoint under the real name
    return path


def save_checkpoint(path: str | Path, model: MambaXCTrack, meta: dict[str, Any] | None = None) -> Path:
    config = model.config.model_dump_json()
    state = {name: tensor.detach().cpu().contiguous() for name, tensor in model.state_dict().items()}
    payload = {"format": FORMAT, "version": VERSION, "config": config, "meta": json.dumps(meta or {}),
               "state_dict": state, "digest": tensor_digest(config, state)}
    return _save_payload(payload, Path(path))


def _load_payload(path: Path) -> dict:
    from needle.perception.datasets.got10k import require_regular_file

    if not path.exists():
        raise DataError(f"checkpoint {path}: file not found")
    require_regular_file(path, "checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, not a torch file, or a pickle asking for code
        raise DataError(f"checkpoint {path}: cannot be read as a weights-only torch file "
                        f"(truncated or not a checkpoint: {type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise DataError(f"checkpoint {path}: not a {FORMAT} checkpoint (missing format tag)")
    if payload.get("version") != VERSION:
        raise DataError(f"checkpoint {path}: format version {payload.get('version')!r}, this build reads {VERSION}")
    return payload


def _check_weights(path: Path, payload: dict, state: dict[str, torch.Tensor], require_digest: bool) -> None:
    stored = payload.get("digest")
    if stored is None:
        if require_digest:
            warnings.warn(f"checkpoint {path} has no integrity digest (saved before digests), so damage to its "
                          f"weights cannot be detected; if it is the file you trust, add one with "
                          f"`python -m needle.perception.checkpoint stamp {path}`", MissingDigestWarning,
                          stacklevel=4)
    elif not isinstance(stored, str) or stored != tensor_digest(payload["config"], state):
        raise DataError(f"checkpoint {path}: weights or config do not match the file's digest (the file was "
                        "damaged or edited after saving); use an intact copy")
    bad = [name for name, tensor in state.items()
           if (tensor.is_floating_point() or tensor.is_complex()) and not bool(torch.isfinite(tensor).all())]
    if bad:
        raise DataError(f"checkpoint {path}: {len(bad)} of {len(state)} tensors hold NaN or infinity "
                        f"(e.g. {bad[0]}); such weights cannot track")


def read_checkpoint(path: str | Path, require_digest: bool = True
                    ) -> tuple[ModelConfig, dict[str, torch.Tensor], dict[str, Any]]:
    """Config, weights and meta of a checkpoint, checked (format, config, digest, finite weights).
    `require_digest` False skips the missing-digest warning (for the stamp command itself)."""
    path = Path(path)
    payload = _load_payload(path)
    try:
        stored = json.loads(payload["config"])
        if isinstance(stored, dict):
            # saved before SSMX-Corr had a layout switch: those weights learned the per-submap scan
            stored.setdefault("xcorr_scan", "per_submap")
        config = check_config_size(validate(ModelConfig, stored, source=f"checkpoint {path} config"),
                                   f"checkpoint {path}")
        meta = json.loads(payload.get("meta") or "{}")
    except (KeyError, TypeError, json.JSONDecodeError, ConfigError) as exc:
        raise DataError(f"checkpoint {path}: bad model config ({exc})") from None
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                              for k, v in state.items()):
        raise DataError(f"checkpoint {path}: state_dict missing or not a dict of tensors")
    if not isinstance(meta, dict):
        raise DataError(f"checkpoint {path}: meta is not a JSON object")
    _check_weights(path, payload, state, require_digest)
    return config, state, meta


def _fits_architecture(path, config: ModelConfig, state: dict[str, torch.Tensor]) -> None:
    """The weights' names and shapes against the architecture `config` builds, on torch's meta device
    (shapes only), so nothing is allocated for a config the weights do not fit."""
    with torch.device("meta"):
        expected = build_model(config).state_dict()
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


def load_model(path: str | Path, config_override: dict[str, Any] | None = None) -> tuple[MambaXCTrack, dict]:
    """Build the model a checkpoint describes and load its weights (eval mode). `config_override` may
    change fields that do not affect weights (e.g. scan_backend)."""
    config, state, meta = read_checkpoint(path)
    if config_override:
        config = validate(ModelConfig, {**config.model_dump(), **config_override}, source="config override")
    _fits_architecture(path, config, state)
    model = build_model(config)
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
    payload = _load_payload(Path(source))
    meta = json.loads(payload.get("meta") or "{}")
    meta[CALIBRATION_KEY] = calibration.to_json()
    payload["meta"] = json.dumps(meta)               # meta is outside the digest: it stays valid
    out = Path(out)
    if out.is_dir():
        raise UserError(f"--out {out}: is a folder; give the new checkpoint's file name")
    return _save_payload(payload, out)


def stamp_digest(path: str | Path) -> bool:
    """Add the digest to a checkpoint saved before digests (weights, config and meta unchanged, file
    replaced atomically) after the checks loading makes; False if it already has a valid one."""
    path = Path(path)
    config, state, _ = read_checkpoint(path, require_digest=False)
    payload = _load_payload(path)
    if payload.get("digest") is not None:
        return False                                  # read_checkpoint verified it
    _fits_architecture(path, config, state)
    payload["digest"] = tensor_digest(payload["config"], payload["state_dict"])
    _save_payload(payload, path)
    return True


def main(argv: list[str] | None = None) -> int:
    """python -m needle.perception.checkpoint stamp FILE [FILE ...]"""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) < 2 or argv[0] != "stamp":
        print("usage: python -m needle.perception.checkpoint stamp FILE [FILE ...]", file=sys.stderr)
        return 2
    try:
        for name in argv[1:]:
            added = stamp_digest(name)
            print(f"{name}: {'digest added' if added else 'already has a valid digest'}")
    except UserError as exc:
        print(f"stamp: error: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
