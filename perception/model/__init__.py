"""MambaXCTrack model: config presets and switches, backbone, Mamba heads with SSMX-Corr and CIS,
motion descriptor, centre prediction head."""
from needle.perception.model.config import PRESETS, VARIANTS, ModelConfig, preset
from needle.perception.model.mambaxctrack import MambaXCTrack, build_model
from needle.perception.model.motion import MotionQueue, descriptor_from_boxes
from needle.perception.model.prediction_head import decode, head_targets
from needle.perception.model.loss import tracking_loss

__all__ = ["ModelConfig", "PRESETS", "VARIANTS", "preset", "MambaXCTrack", "build_model", "MotionQueue",
           "descriptor_from_boxes", "decode", "head_targets", "tracking_loss"]
