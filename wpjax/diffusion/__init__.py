"""EDM diffusion core shared by the world model, the action prior and Diffusion Policy.

Pure, jittable functions over one example of any shape, with the denoiser network passed in as
``net_fn(x_in, c_noise, cond) -> F``; vmap them for batches. Defaults are DIAMOND's.
"""

from wpjax.diffusion.edm import (
    EDMConfig,
    NetFn,
    Preconditioners,
    add_noise,
    denoise,
    denoise_with_output,
    effective_sigma,
    loss,
    loss_and_denoised,
    network_target,
    preconditioners,
    sample_training_sigma,
)
from wpjax.diffusion.samplers import (
    initial_noise,
    karras_sigmas,
    num_network_calls,
    sample,
    solve,
)

__all__ = [
    "EDMConfig",
    "NetFn",
    "Preconditioners",
    "add_noise",
    "denoise",
    "denoise_with_output",
    "effective_sigma",
    "initial_noise",
    "karras_sigmas",
    "loss",
    "loss_and_denoised",
    "network_target",
    "num_network_calls",
    "preconditioners",
    "sample",
    "sample_training_sigma",
    "solve",
]
