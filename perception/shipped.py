"""Where the shipped models live. They are trained by the project's own commands (README,
"Shipped model") and ship inside the package, so nothing is downloaded at run time."""
from __future__ import annotations

from pathlib import Path

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_MODEL = CHECKPOINT_DIR / "lite.pt"
# Baselines trained with the same budget as the shipped model, so that a comparison with it is fair:
# label -> file.
BASELINES = {"v3-convxcorr": CHECKPOINT_DIR / "lite_v3.pt", "v4-nomotion": CHECKPOINT_DIR / "lite_v4.pt"}


def default_checkpoint() -> Path:
    return DEFAULT_MODEL


def shipped_baselines() -> dict[str, Path]:
    """The baseline checkpoints that are present in this build."""
    return {label: path for label, path in BASELINES.items() if path.is_file()}
