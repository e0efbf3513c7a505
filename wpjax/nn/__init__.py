"""Shared Flax NNX building blocks: embeddings, (adaptive) group norm, U-Net blocks, denoiser,
transformer blocks, augmentation, the static half of a model."""

from wpjax.nn.augment import random_shift
from wpjax.nn.blocks import Downsample, ResBlock, SelfAttention2d, Upsample, conv3x3
from wpjax.nn.embeddings import Buffer, FourierFeatures
from wpjax.nn.norm import AdaGroupNorm, GroupNorm, group_norm, num_groups
from wpjax.nn.static import StaticModel
from wpjax.nn.transformer import Transformer, TransformerBlock
from wpjax.nn.unet import Denoiser, DenoiserConfig, count_params

__all__ = [
    "AdaGroupNorm",
    "Buffer",
    "Denoiser",
    "DenoiserConfig",
    "Downsample",
    "FourierFeatures",
    "GroupNorm",
    "ResBlock",
    "SelfAttention2d",
    "StaticModel",
    "Transformer",
    "TransformerBlock",
    "Upsample",
    "conv3x3",
    "count_params",
    "group_norm",
    "num_groups",
    "random_shift",
]
