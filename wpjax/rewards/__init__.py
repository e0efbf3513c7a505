"""Rewards computed from images: geometric (pose tracker), latent distance, progress from video.

Every reward follows DESIGN §3: ``reward(params, frames [T, ...], actions [T, A], goal) -> [T]``,
pure and differentiable with respect to frames and actions.

- Geometric: :mod:`wpjax.rewards.tracker` (a CNN pose tracker trained on random simulated poses)
  and :mod:`wpjax.rewards.geometric` (pose and action costs on its output).
- Latent distance: :mod:`wpjax.rewards.latent` on any encoder of :mod:`wpjax.rewards.encoders`
  (the in-project one, or DINOv2 of :mod:`wpjax.rewards.dinov2` with published weights).
- Progress from video: :mod:`wpjax.rewards.progress` (a Rank2Reward-style energy of a frame given
  the start and goal frames, trained with a Bradley–Terry objective on video chunks).
"""

from wpjax.rewards.dinov2 import DINOV2_VITB14, DINOV2_VITS14, Dinov2, Dinov2Config, load_dinov2
from wpjax.rewards.dinov2 import encoder as dinov2_encoder
from wpjax.rewards.dinov2 import preprocess as dinov2_preprocess
from wpjax.rewards.encoders import (
    ConvEncoderNet,
    EncodeFn,
    EncoderConfig,
    conv_encoder,
    encoder_from_config,
    load_encoder,
    pixel_encoder,
    split_encoder,
)
from wpjax.rewards.geometric import GeometricRewardConfig, geometric_reward, pose_cost
from wpjax.rewards.latent import (
    LatentReward,
    LatentRewardConfig,
    ObjectGoal,
    Segmenter,
    colour_segmenter,
    cosine_distance,
    l2_distance,
    latent_reward,
    mask_frames,
    scene_segmenter,
    spearman,
)
from wpjax.rewards.progress import (
    ProgressConfig,
    ProgressGoal,
    ProgressReward,
    ProgressTrainConfig,
    bradley_terry_loss,
    freeze_encoder,
)
from wpjax.rewards.progress import load as load_progress
from wpjax.rewards.tracker import Tracker, TrackerConfig, load_tracker

__all__ = [
    "DINOV2_VITB14",
    "DINOV2_VITS14",
    "ConvEncoderNet",
    "Dinov2",
    "Dinov2Config",
    "EncodeFn",
    "EncoderConfig",
    "GeometricRewardConfig",
    "LatentReward",
    "LatentRewardConfig",
    "ObjectGoal",
    "ProgressConfig",
    "ProgressGoal",
    "ProgressReward",
    "ProgressTrainConfig",
    "Segmenter",
    "Tracker",
    "TrackerConfig",
    "bradley_terry_loss",
    "colour_segmenter",
    "conv_encoder",
    "cosine_distance",
    "dinov2_encoder",
    "dinov2_preprocess",
    "encoder_from_config",
    "freeze_encoder",
    "geometric_reward",
    "l2_distance",
    "latent_reward",
    "load_dinov2",
    "load_encoder",
    "load_progress",
    "load_tracker",
    "mask_frames",
    "pixel_encoder",
    "pose_cost",
    "scene_segmenter",
    "spearman",
    "split_encoder",
]
