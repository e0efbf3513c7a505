"""The diffusion world model: DIAMOND's denoiser wrapped for autoregressive frame generation.

Conventions (one example; ``vmap`` for batches):

- Frames are uint8 ``[H, W, C]`` (``C = 3·n_views``); the network sees them as float32 in
  [−1, 1] (:func:`frames_to_float`, :func:`float_to_frames`).
- A dataset episode pairs ``frames[t]`` with ``actions[t]``, the action taken *after* observing
  ``frames[t]`` (it leads to ``frames[t + 1]``).
- Frame ``t`` is predicted from frames ``t−h .. t−1`` and actions ``t−h .. t−1``.
- :class:`WorldModelState` holds the last ``h`` frames and, aligned with them, the action that
  *led to* each frame: ``state.actions[i]`` was taken after the frame before ``state.frames[i]``.
  ``step(params, state, a, key)`` conditions on ``state.frames`` and
  ``[state.actions[1:], a]``; ``state.actions[0]`` (the action before the oldest frame) does not
  influence the next frame and may be zeros. From an episode window starting at ``s``:
  ``init_state(frames[s:s+h], actions[s-1:s+h-1])`` (zeros for ``actions[-1]``).

Parameters follow the NNX split discipline: :meth:`WorldModel.create` returns a static holder
(graph definition, configs and the fixed Fourier frequencies) and ``params``, the ``nnx.Param``
state (the only thing to train, optimise and checkpoint). All methods are pure functions of
``(params, ..., key)`` that can be passed to ``jax.jit`` / ``jax.vmap`` / planners.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from wpjax import diffusion
from wpjax.diffusion import EDMConfig
from wpjax.nn import Denoiser, DenoiserConfig, StaticModel


def frames_to_float(frames: jax.Array) -> jax.Array:
    """uint8 frames (any shape) → float32 in [−1, 1]."""
    return jnp.asarray(frames).astype(jnp.float32) / 127.5 - 1.0


def float_to_frames(x: jax.Array) -> jax.Array:
    """Float images in [−1, 1] (clamped) → uint8, rounding to the nearest of 256 levels."""
    return jnp.round((jnp.clip(x, -1.0, 1.0) + 1.0) * 127.5).astype(jnp.uint8)


def quantize(x: jax.Array) -> jax.Array:
    """Clamp to [−1, 1] and snap to the 8-bit grid, staying in float32 (no gradient)."""
    return jax.lax.stop_gradient(frames_to_float(float_to_frames(x)))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WorldModelState:
    """Fixed-size history of the world model (a pytree; batch it with ``vmap``).

    Attributes:
        frames: the last ``h`` frames, oldest first, uint8 ``[h, H, W, C]``.
        actions: the action that led to each of those frames, float32 ``[h, A]``.
    """

    frames: jax.Array  # [h, H, W, C] uint8
    actions: jax.Array  # [h, A] float32


def init_state(frames: jax.Array, actions: jax.Array) -> WorldModelState:
    """Build a :class:`WorldModelState`, checking shapes and dtypes.

    Args:
        frames: uint8 ``[h, H, W, C]``, oldest first.
        actions: ``[h, A]``; ``actions[i]`` led to ``frames[i]`` (see the module docstring).

    Returns:
        The state, with actions cast to float32.

    Raises:
        ValueError: on a wrong rank, dtype or mismatched history length.
    """
    frames, actions = jnp.asarray(frames), jnp.asarray(actions)
    if frames.ndim != 4 or frames.dtype != jnp.uint8:
        raise ValueError(
            f"init_state: frames must be uint8 [h, H, W, C], got {frames.dtype} {frames.shape}"
        )
    if actions.ndim != 2 or actions.shape[0] != frames.shape[0]:
        raise ValueError(
            f"init_state: actions must be [h={frames.shape[0]}, A], got {actions.shape}"
        )
    return WorldModelState(frames=frames, actions=actions.astype(jnp.float32))


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """The denoiser sizes and the EDM settings (sampling: 3 Euler steps by default)."""

    denoiser: DenoiserConfig = DenoiserConfig()
    edm: EDMConfig = EDMConfig()


@dataclasses.dataclass(frozen=True, eq=False)
class WorldModel(StaticModel):
    """Static half of the world model; pair it with ``params`` from :meth:`create`.

    Attributes:
        config: sizes and EDM settings.
        graphdef: NNX graph definition of the :class:`~wpjax.nn.Denoiser`.
        buffers: its fixed non-trainable arrays (Fourier frequencies, set by the config's
            ``fourier_seed``, so rebuilding from the config reproduces them).
    """

    config: WorldModelConfig

    @classmethod
    def create(cls, config: WorldModelConfig, key: jax.Array) -> tuple[WorldModel, nnx.State]:
        """Initialise a denoiser; returns ``(world_model, params)``."""
        return cls.from_module(config, Denoiser(config.denoiser, rngs=nnx.Rngs(params=key)))

    @property
    def history(self) -> int:
        """Number h of past frames and actions conditioned on."""
        return self.config.denoiser.history

    def net_fn(self, params: nnx.State) -> diffusion.NetFn:
        """Raw network F for one frame: ``F(x_in [H, W, C], c_noise [], cond) -> [H, W, C]``
        with ``cond = (past frames [h, H, W, C] in [−1, 1], past actions [h, A])``."""
        model = self.network(params)
        sigma_data = self.config.edm.sigma_data

        def net_fn(x_in, c_noise, cond):
            past, actions = cond
            out = model(x_in[None], c_noise[None], past[None] / sigma_data, actions[None])
            return out[0]

        return net_fn

    def _check_state(self, state: WorldModelState, action: jax.Array | None = None) -> None:
        c = self.config.denoiser
        shape = state.frames.shape
        if (
            len(shape) != 4
            or shape[0] != c.history
            or shape[-1] != c.frame_channels
            or state.frames.dtype != jnp.uint8
        ):
            raise ValueError(
                f"state.frames must be uint8 [{c.history}, H, W, {c.frame_channels}] (vmap for "
                f"batches), got {state.frames.dtype} {shape}"
            )
        if state.actions.shape != (c.history, c.action_dim):
            raise ValueError(
                f"state.actions must be [{c.history}, {c.action_dim}], got {state.actions.shape}"
            )
        if action is not None and jnp.shape(action) != (c.action_dim,):
            raise ValueError(f"action must be [{c.action_dim}], got {jnp.shape(action)}")

    def step(
        self, params: nnx.State, state: WorldModelState, action: jax.Array, key: jax.Array
    ) -> tuple[WorldModelState, jax.Array]:
        """Generate the next frame after taking ``action`` and shift the history.

        Args:
            params: denoiser parameters.
            state: current history (one example).
            action: the action taken now, ``[A]``.
            key: PRNG key of the sampler's starting noise.

        Returns:
            ``(new_state, frame)`` with the generated frame uint8 ``[H, W, C]`` (sampled with
            ``config.edm``, clamped to [−1, 1] and quantised to 8 bits).
        """
        self._check_state(state, action)
        actions = jnp.concatenate([state.actions[1:], jnp.asarray(action, jnp.float32)[None]])
        cond = (frames_to_float(state.frames), actions)  # [h, H, W, C], [h, A]
        shape = state.frames.shape[1:]
        x = diffusion.sample(self.net_fn(params), key, shape, cond, self.config.edm)
        frame = float_to_frames(x)  # [H, W, C] uint8
        frames = jnp.concatenate([state.frames[1:], frame[None]])
        return WorldModelState(frames=frames, actions=actions), frame

    def rollout(
        self, params: nnx.State, state: WorldModelState, actions: jax.Array, key: jax.Array
    ) -> tuple[WorldModelState, jax.Array]:
        """Apply :meth:`step` for each of ``actions`` ``[T, A]`` with ``lax.scan``.

        Step ``t`` uses ``jax.random.split(key, T)[t]``.

        Returns:
            ``(final_state, frames)`` with the generated frames uint8 ``[T, H, W, C]``.
        """
        actions = jnp.asarray(actions, jnp.float32)
        if actions.ndim != 2:
            raise ValueError(f"rollout: actions must be [T, A], got {actions.shape}")
        keys = jax.random.split(key, actions.shape[0])

        def body(s, inputs):
            return self.step(params, s, *inputs)

        return jax.lax.scan(body, state, (actions, keys))

    def rollout_float(
        self,
        params: nnx.State,
        state: WorldModelState,
        actions: jax.Array,
        key: jax.Array,
        quantization: str = "straight_through",
    ) -> jax.Array:
        """A differentiable :meth:`rollout`: float frames, gradients to the actions and params.

        The history is carried in float32; each generated frame is clamped to [−1, 1] and, with
        ``quantization="straight_through"`` (the default), snapped to the 8-bit grid in the
        forward pass while the gradient passes through as if it were not (so the frames equal
        ``frames_to_float`` of :meth:`rollout`'s up to rounding flips); ``"none"`` keeps the
        unquantised values (a smooth function, for finite-difference checks and for
        optimising actions by gradient).

        Args:
            params: denoiser parameters.
            state: the starting history (uint8 frames).
            actions: ``[T, A]``.
            key: as in :meth:`rollout` (step ``t`` uses ``jax.random.split(key, T)[t]``).
            quantization: ``"straight_through"`` or ``"none"``.

        Returns:
            Generated frames, float32 ``[T, H, W, C]`` in [−1, 1].
        """
        if quantization not in ("straight_through", "none"):
            raise ValueError(f"quantization must be 'straight_through' or 'none', got "
                             f"{quantization!r}")  # fmt: skip
        self._check_state(state, None)
        actions = jnp.asarray(actions, jnp.float32)
        a = self.config.denoiser.action_dim
        if actions.ndim != 2 or actions.shape[1] != a:
            raise ValueError(f"rollout_float: actions must be [T, {a}], got {actions.shape}")
        shape = state.frames.shape[1:]
        net = self.net_fn(params)

        def body(carry, inputs):
            past, past_actions = carry  # [h, H, W, C] float, [h, A]
            action, k = inputs
            past_actions = jnp.concatenate([past_actions[1:], action[None]])
            x = jnp.clip(diffusion.sample(net, k, shape, (past, past_actions), self.config.edm),
                         -1.0, 1.0)  # fmt: skip
            if quantization == "straight_through":
                x = x + jax.lax.stop_gradient(quantize(x) - x)
            return (jnp.concatenate([past[1:], x[None]]), past_actions), x

        carry = (frames_to_float(state.frames), state.actions.astype(jnp.float32))
        keys = jax.random.split(key, actions.shape[0])
        _, frames = jax.lax.scan(body, carry, (actions, keys))
        return frames

    def _check_batch(self, frames: jax.Array, actions: jax.Array) -> None:
        c, h = self.config.denoiser, self.history
        if frames.ndim != 5 or frames.dtype != jnp.uint8 or frames.shape[-1] != c.frame_channels:
            raise ValueError(
                f"batch['frames'] must be uint8 [B, T, H, W, {c.frame_channels}], got "
                f"{frames.dtype} {frames.shape}"
            )
        b, t = frames.shape[:2]
        if t < h + 1:
            raise ValueError(f"batch['frames'] needs T >= h + 1 = {h + 1} frames, got {t}")
        if actions.ndim != 3 or actions.shape[0] != b or actions.shape[1] < t - 1:
            raise ValueError(
                f"batch['actions'] must be [{b}, >= {t - 1}, {c.action_dim}], got {actions.shape}"
            )
        if actions.shape[2] != c.action_dim:
            raise ValueError(f"batch['actions'] must have A = {c.action_dim}: {actions.shape}")

    def example_loss(
        self, params: nnx.State, frames: jax.Array, actions: jax.Array, key: jax.Array
    ) -> jax.Array:
        """Denoising loss of one training window (see :meth:`loss`); frames ``[T, H, W, C]``."""
        h = self.history
        x = frames_to_float(frames)  # [T, H, W, C]
        actions = jnp.asarray(actions, jnp.float32)
        n = x.shape[0] - h  # 1 prediction, plus self-fed ones if T > h + 1 (static)
        keys = jax.random.split(key, n)
        net_fn = self.net_fn(params)
        past, losses = x[:h], []
        for i in range(n):
            cond = (past, actions[i : i + h])
            loss, denoised = diffusion.loss_and_denoised(
                net_fn, keys[i], x[h + i], cond, self.config.edm
            )
            losses.append(loss)
            if i + 1 < n:  # condition the next step on the model's own 8-bit estimate
                past = jnp.concatenate([past[1:], quantize(denoised)[None]])
        return jnp.mean(jnp.stack(losses))

    def loss(self, params: nnx.State, batch: Mapping[str, jax.Array], key: jax.Array) -> jax.Array:
        """Mean denoising loss of a batch of episode windows.

        Args:
            params: denoiser parameters.
            batch: ``{"frames": uint8 [B, T, H, W, C], "actions": [B, T (or T − 1), A]}`` with
                ``T = h + 1`` (frame h is predicted from frames 0..h−1 and actions 0..h−1) or
                ``T = h + 2`` (one more, self-fed step: frame h + 1 is predicted from frames
                1..h−1, the model's clamped, 8-bit estimate of frame h, and actions 1..h; its
                loss is averaged with the first). Larger T adds more self-fed steps. Actions
                past index T − 2 are unused.
            key: PRNG key (split per example, then per step into σ and noise).

        Returns:
            The scalar loss (MSE of F against the EDM target, averaged over steps and batch).
        """
        frames, actions = jnp.asarray(batch["frames"]), jnp.asarray(batch["actions"])
        self._check_batch(frames, actions)
        keys = jax.random.split(key, frames.shape[0])
        losses = jax.vmap(self.example_loss, in_axes=(None, 0, 0, 0))(params, frames, actions, keys)
        return jnp.mean(losses)

    def check_teacher(self, teacher: WorldModel) -> None:
        """Raises ValueError unless :meth:`distill_loss` can distil ``teacher`` into this model:
        the same network sizes (compute dtype and group-norm statistics may differ) and the
        same starting noise, so both samplers map the same draw to a frame."""
        ignore = {"dtype": "float32", "fast_variance": False}
        mine = dataclasses.replace(self.config.denoiser, **ignore)
        theirs = dataclasses.replace(teacher.config.denoiser, **ignore)
        if mine != theirs:
            diff = [f.name for f in dataclasses.fields(mine)
                    if getattr(mine, f.name) != getattr(theirs, f.name)]  # fmt: skip
            raise ValueError(f"the teacher's denoiser differs from the student's in {diff}; "
                             f"distillation starts the student from the teacher's parameters")
        a, b = self.config.edm, teacher.config.edm
        if a.init_noise != b.init_noise or (a.init_noise == "sigma_max"
                                            and a.sigma_max != b.sigma_max):  # fmt: skip
            raise ValueError(f"student and teacher must start from the same noise: init_noise "
                             f"{a.init_noise!r} / {b.init_noise!r}, sigma_max {a.sigma_max} / "
                             f"{b.sigma_max}")

    def example_distill_loss(
        self,
        params: nnx.State,
        frames: jax.Array,
        actions: jax.Array,
        key: jax.Array,
        teacher: WorldModel,
        teacher_params: nnx.State,
    ) -> jax.Array:
        """Sampler-distillation loss of one window (see :meth:`distill_loss`)."""
        h = self.history
        x = frames_to_float(frames)  # [T, H, W, C]
        actions = jnp.asarray(actions, jnp.float32)
        n = x.shape[0] - h
        keys = jax.random.split(key, n)
        student, teach = self.net_fn(params), teacher.net_fn(teacher_params)
        # unclamped, so that the gradient reaches every pixel; the teacher's own clamps stay
        edm = dataclasses.replace(self.config.edm, clamp_denoised=False, clamp_sample=False)
        past, losses = x[:h], []
        for i in range(n):
            cond = (past, actions[i : i + h])
            noise = diffusion.initial_noise(keys[i], x.shape[1:], teacher.config.edm)
            target = jax.lax.stop_gradient(
                diffusion.solve(teach, noise, cond, teacher.config.edm))  # fmt: skip
            pred = diffusion.solve(student, noise, cond, edm)
            losses.append(jnp.mean(jnp.square(pred - target)))
            if i + 1 < n:  # the next step sees the teacher's 8-bit frame, as in its rollouts
                past = jnp.concatenate([past[1:], quantize(target)[None]])
        return jnp.mean(jnp.stack(losses))

    def distill_loss(
        self,
        params: nnx.State,
        batch: Mapping[str, jax.Array],
        key: jax.Array,
        teacher: WorldModel,
        teacher_params: nnx.State,
    ) -> jax.Array:
        """Mean squared error between this model's samples and ``teacher``'s, from the same
        starting noise and history: distils the teacher's sampler (e.g. 3 Euler steps) into
        this model's (e.g. 1 step, so a frame costs one denoiser call instead of three).

        The teacher's frame is computed by its own sampler (clamped, without gradient); this
        model's by its sampler without clamps. ``batch`` is as in :meth:`loss`; with
        ``T > h + 1`` frames the later steps are conditioned on the teacher's 8-bit frames, as
        in a teacher rollout. Check the pair with :meth:`check_teacher` first.
        """
        frames, actions = jnp.asarray(batch["frames"]), jnp.asarray(batch["actions"])
        self._check_batch(frames, actions)
        keys = jax.random.split(key, frames.shape[0])

        def one(f, a, k):
            return self.example_distill_loss(params, f, a, k, teacher, teacher_params)

        losses = jax.vmap(one)(frames, actions, keys)
        return jnp.mean(losses)


def recorded_rollout(
    world_model: WorldModel,
    params: nnx.State,
    frames: jax.Array,
    actions: jax.Array,
    key: jax.Array,
) -> jax.Array:
    """Generate from recorded windows: each window's first ``h`` frames start the model, which
    then rolls out with the window's recorded actions (``jit(vmap(rollout))``, one key each).

    Args:
        world_model, params: the model.
        frames: uint8 ``[N, h + T, H, W, C]``, windows of consecutive dataset frames.
        actions: ``[N, h + T - 1, A]``, the actions taken after each of those frames but the last.
        key: split into ``N`` rollout keys.

    Returns:
        uint8 ``[N, T, H, W, C]``: generated frame ``k`` stands for ``frames[:, h + k]``.
    """
    h = world_model.history
    frames, actions = jnp.asarray(frames), jnp.asarray(actions, jnp.float32)
    if frames.ndim != 5 or actions.ndim != 3 or frames.shape[0] != actions.shape[0]:
        raise ValueError(f"recorded_rollout: frames must be [N, h+T, H, W, C] and actions "
                         f"[N, h+T-1, A], got {frames.shape} and {actions.shape}")
    if frames.shape[1] <= h or actions.shape[1] != frames.shape[1] - 1:
        raise ValueError(f"recorded_rollout: need more than h={h} frames and one action fewer "
                         f"than frames, got {frames.shape[1]} frames, {actions.shape[1]} actions")
    # The action that led to each context frame (zeros before the first; it is not used).
    prev = jnp.concatenate([jnp.zeros_like(actions[:, :1]), actions[:, : h - 1]], axis=1)
    state = jax.vmap(init_state)(frames[:, :h], prev)
    keys = jax.random.split(key, frames.shape[0])
    rollout = jax.jit(jax.vmap(world_model.rollout, in_axes=(None, 0, 0, 0)))
    return rollout(params, state, actions[:, h - 1 :], keys)[1]


def with_sampler(world_model: WorldModel, sampler: str | None = None,
                 num_steps: int | None = None, init_noise: str | None = None,
                 sigma_min: float | None = None) -> WorldModel:
    """``world_model`` generating with another sampler, number of steps, starting noise and/or
    smallest non-zero σ of the schedule (None keeps its own); the parameters are unchanged.

    Raises:
        ValueError: from :class:`wpjax.diffusion.EDMConfig` for an invalid choice.
    """
    new = dict(sampler=sampler, num_steps=num_steps, init_noise=init_noise, sigma_min=sigma_min)
    edm = dataclasses.replace(world_model.config.edm,
                              **{k: v for k, v in new.items() if v is not None})  # fmt: skip
    return dataclasses.replace(world_model,
                               config=dataclasses.replace(world_model.config, edm=edm))


def with_fast_variance(world_model: WorldModel, on: bool = True) -> WorldModel:
    """``world_model`` whose group norms take their statistics in one pass (``on``) or two
    (:attr:`wpjax.nn.DenoiserConfig.fast_variance`); its parameters serve both unchanged. The
    two are one network up to rounding, but rounding matters in bf16: over 16 steps of the
    shipped model, 18-30% of a frame's pixels differ by a level of 256 or more."""
    if world_model.config.denoiser.fast_variance == on:
        return world_model
    den = dataclasses.replace(world_model.config.denoiser, fast_variance=on)
    cfg = dataclasses.replace(world_model.config, denoiser=den)
    # The graph holds the flag, so it is built again (unsafe RBG, as in load: for structure).
    return WorldModel.create(cfg, jax.random.key(0, impl="unsafe_rbg"))[0]


def load(path: str | os.PathLike) -> tuple[WorldModel, nnx.State]:
    """``(world_model, params)`` from an inference checkpoint written by
    ``train/world_model.py`` (``<run>/params``, or a shipped copy such as
    ``checkpoints/world_model_push_t``: its ``config.json`` holds the
    :class:`WorldModelConfig` under ``"model"``).

    Raises:
        wpjax.checkpoint.CheckpointError: on a missing or corrupt checkpoint.
    """
    from wpjax.checkpoint import CheckpointError, load_params, read_params_config

    info = read_params_config(path)
    if "model" not in info:
        raise CheckpointError(f"{path}: config.json has no 'model'; not a world-model checkpoint")
    wm, like = from_config(info["model"])
    return wm, load_params(path, like)


def from_config(model: dict) -> tuple[WorldModel, nnx.State]:
    """``(world_model, initial params)`` of a :class:`WorldModelConfig` dict: a checkpoint's
    ``"model"``, or that of the ``config.json`` a training run writes when it starts. The
    parameters give the structure, shapes and dtypes to load (:func:`load`) or to compile a
    program against before the trained ones exist."""
    from wpjax import config as config_lib

    cfg = config_lib.from_dict(WorldModelConfig, model)
    # Unsafe RBG: initialising only to get the structure (threefry compiles slowly on the CPU).
    return WorldModel.create(cfg, jax.random.key(0, impl="unsafe_rbg"))
