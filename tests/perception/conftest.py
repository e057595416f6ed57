"""Fixtures shared by the perception tests."""
import pytest
import torch

# A MambaXCTrack small enough to run a few frames in a test (lite preset, every part present).
TINY = dict(search_size=64, template_size=32, dim=8, heads=1, state=4, motion_length=6, motion_token_stride=2,
            head_channels=8, lite_widths=(4, 8, 8))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """An untrained tiny model with a motion prompt, saved as a checkpoint without calibration: its
    confidence is low everywhere, so a coasting switch shows in its statuses."""
    from needle.perception.checkpoint import save_checkpoint
    from needle.perception.model import build_model, preset

    torch.manual_seed(0)
    model = build_model(preset("lite", **TINY)).eval()
    return save_checkpoint(tmp_path_factory.mktemp("tiny_checkpoint") / "tiny.pt", model)
