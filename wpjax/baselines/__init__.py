"""Behaviour-cloning baselines trained on goal-directed demonstrations: Diffusion Policy, ACT."""
