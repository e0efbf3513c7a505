"""Rewards computed from images: geometric (pose tracker), latent distance, progress from video.

Every reward follows DESIGN §3: ``reward(params, frames [T, ...], actions [T, A], goal) -> [T]``,
pure and differentiable with respect to frames and actions.
"""
