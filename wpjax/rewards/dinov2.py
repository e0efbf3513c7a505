"""DINOv2 ViT-S/14 and ViT-B/14 in Flax NNX, with a loader for the published Hugging Face weights.

The network is the one of ``transformers.Dinov2Model`` (pre-norm ViT blocks with LayerScale,
exact-erf GELU, LayerNorm eps 1e-6, a final LayerNorm over CLS + patch tokens), so the published
``facebook/dinov2-small`` / ``-base`` weights give the same tokens to float32 precision. Position
embeddings are learnt for a 37×37 grid (518-px pretraining) plus CLS and resized bicubically,
exactly as ``interpolate_pos_encoding`` of the HF model, for other input sizes.

Images are channels-last, ``[B, H, W, 3]``; :func:`preprocess` resizes and applies the ImageNet
mean/std that the network expects. Weights are never downloaded: :func:`load_dinov2` reads a
local ``model.safetensors`` or PyTorch state dict (``.bin``/``.pth``/``.pt``); ``safetensors``
or ``torch`` is imported only when such a file is read.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class Dinov2Config:
    """Sizes of a DINOv2 ViT; the defaults are ViT-S/14 (:data:`DINOV2_VITS14`).

    Attributes:
        hidden_size: token width D.
        depth: number of transformer blocks.
        num_heads: attention heads (``hidden_size`` must be divisible by it).
        mlp_ratio: MLP hidden width over ``hidden_size`` (an int, as in HF).
        patch_size: side p of the square patches, in pixels.
        image_size: pretraining resolution; position embeddings are learnt for a grid of
            ``image_size // patch_size`` squared patches (plus CLS).
        num_channels: input channels.
        layer_norm_eps: epsilon of every LayerNorm.
        layerscale_init: initial LayerScale value (only for randomly initialised models).
        dtype: compute dtype, ``"float32"`` or ``"bfloat16"`` (parameters stay float32).
    """

    hidden_size: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: int = 4
    patch_size: int = 14
    image_size: int = 518
    num_channels: int = 3
    layer_norm_eps: float = 1e-6
    layerscale_init: float = 1.0
    dtype: str = "float32"

    def __post_init__(self) -> None:
        for name in ("hidden_size", "depth", "num_heads", "patch_size", "num_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"Dinov2Config.{name} must be >= 1, got {getattr(self, name)}")
        if self.hidden_size % self.num_heads:
            raise ValueError(
                f"Dinov2Config.hidden_size ({self.hidden_size}) must be divisible by num_heads "
                f"({self.num_heads})"
            )
        if self.image_size < self.patch_size:
            raise ValueError(
                f"Dinov2Config.image_size ({self.image_size}) must be >= patch_size "
                f"({self.patch_size})"
            )
        if self.mlp_hidden < 1:
            raise ValueError(f"Dinov2Config.mlp_ratio must be positive, got {self.mlp_ratio}")
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"Dinov2Config.dtype must be float32 or bfloat16, got {self.dtype}")

    @property
    def grid_size(self) -> int:
        """Side of the pretraining patch grid (37 for 518 px and patch 14)."""
        return self.image_size // self.patch_size

    @property
    def mlp_hidden(self) -> int:
        """Hidden width of the MLP, ``int(hidden_size * mlp_ratio)`` as in HF."""
        return int(self.hidden_size * self.mlp_ratio)

    @property
    def compute_dtype(self) -> jnp.dtype:
        """The ``jnp`` compute dtype."""
        return jnp.dtype(self.dtype)


DINOV2_VITS14 = Dinov2Config(hidden_size=384, depth=12, num_heads=6)
DINOV2_VITB14 = Dinov2Config(hidden_size=768, depth=12, num_heads=12)


def _cubic_weights(t: np.ndarray, a: float = -0.75) -> np.ndarray:
    """PyTorch's bicubic taps at offsets -1, 0, 1, 2 for fractional positions ``t`` [n]."""

    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    return np.stack([far(t + 1), near(t), near(1 - t), far(2 - t)], axis=-1)  # [n, 4]


def bicubic_matrix(in_size: int, out_size: int) -> np.ndarray:
    """Matrix ``M`` [out, in] with ``M @ x`` = ``torch.nn.functional.interpolate(x,
    size=out_size, mode="bicubic", align_corners=False)`` along one axis (edge taps clamped)."""
    src = (np.arange(out_size, dtype=np.float64) + 0.5) * (in_size / out_size) - 0.5
    base = np.floor(src)
    w = _cubic_weights(src - base)  # [out, 4]
    idx = np.clip(base[:, None].astype(np.int64) + np.arange(-1, 3), 0, in_size - 1)  # [out, 4]
    m = np.zeros((out_size, in_size), np.float64)
    np.add.at(m, (np.repeat(np.arange(out_size), 4), idx.ravel()), w.ravel())
    return m.astype(np.float32)


class Block(nnx.Module):
    """Pre-norm ViT block: ``x + ls1·attn(norm1(x))``, then ``x + ls2·mlp(norm2(x))``."""

    def __init__(self, config: Dinov2Config, *, rngs: nnx.Rngs):
        c, d = config, config.hidden_size
        kw = {"dtype": c.compute_dtype, "rngs": rngs}
        init = nnx.initializers.truncated_normal(0.02)
        lin = {"kernel_init": init, **kw}
        ln = {"epsilon": c.layer_norm_eps, "use_fast_variance": False, **kw}
        self.num_heads = c.num_heads
        self.norm1 = nnx.LayerNorm(d, **ln)
        self.query = nnx.Linear(d, d, **lin)
        self.key = nnx.Linear(d, d, **lin)
        self.value = nnx.Linear(d, d, **lin)
        self.out = nnx.Linear(d, d, **lin)
        self.ls1 = nnx.Param(jnp.full((d,), c.layerscale_init, jnp.float32))
        self.norm2 = nnx.LayerNorm(d, **ln)
        self.fc1 = nnx.Linear(d, c.mlp_hidden, **lin)
        self.fc2 = nnx.Linear(c.mlp_hidden, d, **lin)
        self.ls2 = nnx.Param(jnp.full((d,), c.layerscale_init, jnp.float32))

    def __call__(self, x: jax.Array) -> jax.Array:
        """Tokens ``[B, N, D]`` → ``[B, N, D]``."""
        b, n, d = x.shape
        h = self.norm1(x)
        heads = (b, n, self.num_heads, d // self.num_heads)
        q, k, v = (f(h).reshape(heads) for f in (self.query, self.key, self.value))  # [B, N, H, d]
        a = jax.nn.dot_product_attention(q, k, v).reshape(b, n, d)  # [B, N, D]
        x = x + self.out(a) * self.ls1[...].astype(x.dtype)
        h = self.fc2(jax.nn.gelu(self.fc1(self.norm2(x)), approximate=False))
        return x + h * self.ls2[...].astype(x.dtype)


class Dinov2(nnx.Module):
    """DINOv2 vision transformer (no heads): images → final-LayerNorm CLS + patch tokens.

    Args:
        config: sizes (:data:`DINOV2_VITS14`, :data:`DINOV2_VITB14` or a small test config).
        rngs: random initialisation; use :func:`load_dinov2` for the published weights.
    """

    def __init__(self, config: Dinov2Config, *, rngs: nnx.Rngs):
        c, d, p = config, config.hidden_size, config.patch_size
        self.config = config
        init = nnx.initializers.truncated_normal(0.02)
        self.patch_embed = nnx.Conv(
            c.num_channels, d, kernel_size=(p, p), strides=(p, p), padding="VALID",
            kernel_init=init, dtype=c.compute_dtype, rngs=rngs,
        )
        self.cls_token = nnx.Param(init(rngs.params(), (d,)))  # [D]
        self.pos_embed = nnx.Param(init(rngs.params(), (1 + c.grid_size**2, d)))  # [1 + G², D]
        self.blocks = nnx.List([Block(c, rngs=rngs) for _ in range(c.depth)])
        self.norm = nnx.LayerNorm(
            d, epsilon=c.layer_norm_eps, use_fast_variance=False, dtype=c.compute_dtype, rngs=rngs
        )

    def position_embeddings(self, h: int, w: int) -> jax.Array:
        """CLS + patch position embeddings ``[1 + h·w, D]`` for an ``h × w`` patch grid,
        resized bicubically from the pretraining grid (as HF ``interpolate_pos_encoding``)."""
        g = self.config.grid_size
        pos = self.pos_embed[...]  # [1 + G², D]
        if (h, w) == (g, g):
            return pos
        grid = pos[1:].reshape(g, g, -1)  # [G, G, D]
        mh, mw = jnp.asarray(bicubic_matrix(g, h)), jnp.asarray(bicubic_matrix(g, w))
        grid = jnp.einsum("ig,jk,gkd->ijd", mh, mw, grid, precision="highest")  # [h, w, D]
        return jnp.concatenate([pos[:1], grid.reshape(h * w, -1)], axis=0)

    def __call__(self, images: jax.Array) -> jax.Array:
        """Tokens of normalised images (see :func:`preprocess`).

        Args:
            images: float ``[B, H, W, C]``, ``H, W >= patch_size``; pixels past the last full
                patch are dropped (as in HF).

        Returns:
            float32 ``[B, 1 + (H // p)·(W // p), D]``: CLS first, then patches row by row,
            after the final LayerNorm (HF's ``last_hidden_state``).
        """
        c, p = self.config, self.config.patch_size
        if images.ndim != 4 or images.shape[-1] != c.num_channels:
            raise ValueError(
                f"Dinov2 images must be [B, H, W, {c.num_channels}], got {images.shape}"
            )
        b, hh, ww, _ = images.shape
        if hh < p or ww < p:
            raise ValueError(f"Dinov2 images must be at least {p}x{p} pixels, got {hh}x{ww}")
        x = self.patch_embed(images.astype(c.compute_dtype))  # [B, h, w, D]
        _, h, w, d = x.shape
        cls = jnp.broadcast_to(self.cls_token[...].astype(x.dtype), (b, 1, d))
        x = jnp.concatenate([cls, x.reshape(b, h * w, d)], axis=1)  # [B, 1 + h·w, D]
        x = x + self.position_embeddings(h, w).astype(x.dtype)[None]
        for block in self.blocks:
            x = block(x)
        return self.norm(x).astype(jnp.float32)

    def embed(self, images: jax.Array, pool: str = "cls") -> jax.Array:
        """One embedding per image, ``[B, D]``: the CLS token (``pool="cls"``, HF's
        ``pooler_output``) or the mean of the patch tokens (``pool="mean"``)."""
        tokens = self(images)  # [B, 1 + N, D]
        if pool == "cls":
            return tokens[:, 0]
        if pool == "mean":
            return tokens[:, 1:].mean(axis=1)
        raise ValueError(f"Dinov2.embed pool must be 'cls' or 'mean', got {pool!r}")


def preprocess(images: jax.Array, size: int | tuple[int, int] = 224) -> jax.Array:
    """Resize (bicubic, antialiased) and normalise with the ImageNet mean/std.

    Args:
        images: ``[B, H, W, 3]``, uint8 in [0, 255] or float in [0, 1] (the float path is
            differentiable).
        size: output side, or ``(height, width)``; multiples of 14 use every pixel.

    Returns:
        float32 ``[B, size, size, 3]``, ready for :class:`Dinov2`.
    """
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"preprocess images must be [B, H, W, 3], got {images.shape}")
    if images.dtype == jnp.uint8:
        x = images.astype(jnp.float32) / 255.0
    elif jnp.issubdtype(images.dtype, jnp.floating):
        x = images.astype(jnp.float32)
    else:
        raise ValueError(f"preprocess images must be uint8 or float in [0, 1], got {images.dtype}")
    h, w = (size, size) if isinstance(size, int) else size
    if (h, w) != x.shape[1:3]:
        x = jax.image.resize(x, (x.shape[0], h, w, 3), method="bicubic", antialias=True)
    return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def encoder(
    model: Dinov2, *, pool: str = "cls", size: int | tuple[int, int] | None = 224
) -> tuple[Callable[[nnx.State, jax.Array], jax.Array], nnx.State]:
    """Split ``model`` into a pure encoder ``encode(params, images) -> [B, D]`` and its params.

    ``encode`` merges the params into the model's graph, applies :func:`preprocess` (unless
    ``size`` is None, in which case images must already be normalised) and :meth:`Dinov2.embed`;
    it can be jitted, vmapped and differentiated with respect to params and (float) images.

    Returns:
        ``(encode, params)``.
    """
    graphdef, params = nnx.split(model)

    def encode(params: nnx.State, images: jax.Array) -> jax.Array:
        x = images if size is None else preprocess(images, size)
        return nnx.merge(graphdef, params).embed(x, pool=pool)  # [B, D]

    return encode, params


# ---- the Hugging Face ``transformers`` layout ---------------------------------------------------

# transformers >= 5 names in memory -> the names in the published files.
_RENAMES = (
    (r"\.attention\.q_proj\.", ".attention.attention.query."),
    (r"\.attention\.k_proj\.", ".attention.attention.key."),
    (r"\.attention\.v_proj\.", ".attention.attention.value."),
    (r"\.attention\.o_proj\.", ".attention.output.dense."),
)
# Present in published files but not used by the network.
_IGNORED = ("embeddings.mask_token",)


def _param_table(config: Dinov2Config) -> dict[str, tuple[tuple, tuple[int, ...], Callable]]:
    """HF key -> (NNX path, HF shape, HF array -> NNX array)."""
    d, m, p, ch = config.hidden_size, config.mlp_hidden, config.patch_size, config.num_channels
    n = 1 + config.grid_size**2
    keep = np.asarray
    lin = np.transpose  # torch Linear weight [out, in] -> kernel [in, out]
    t: dict[str, tuple[tuple, tuple[int, ...], Callable]] = {
        "embeddings.cls_token": (("cls_token",), (1, 1, d), lambda a: a.reshape(d)),
        "embeddings.position_embeddings": (("pos_embed",), (1, n, d), lambda a: a.reshape(n, d)),
        "embeddings.patch_embeddings.projection.weight": (
            ("patch_embed", "kernel"), (d, ch, p, p), lambda a: a.transpose(2, 3, 1, 0)),
        "embeddings.patch_embeddings.projection.bias": (("patch_embed", "bias"), (d,), keep),
        "layernorm.weight": (("norm", "scale"), (d,), keep),
        "layernorm.bias": (("norm", "bias"), (d,), keep),
    }
    linears = {  # HF name -> (NNX name, fan in, fan out)
        "attention.attention.query": ("query", d, d),
        "attention.attention.key": ("key", d, d),
        "attention.attention.value": ("value", d, d),
        "attention.output.dense": ("out", d, d),
        "mlp.fc1": ("fc1", d, m),
        "mlp.fc2": ("fc2", m, d),
    }
    for i in range(config.depth):
        pre, blk = f"encoder.layer.{i}.", ("blocks", i)
        for hf, (name, fan_in, fan_out) in linears.items():
            t[pre + hf + ".weight"] = ((*blk, name, "kernel"), (fan_out, fan_in), lin)
            t[pre + hf + ".bias"] = ((*blk, name, "bias"), (fan_out,), keep)
        for j in (1, 2):
            t[f"{pre}norm{j}.weight"] = ((*blk, f"norm{j}", "scale"), (d,), keep)
            t[f"{pre}norm{j}.bias"] = ((*blk, f"norm{j}", "bias"), (d,), keep)
            t[f"{pre}layer_scale{j}.lambda1"] = ((*blk, f"ls{j}"), (d,), keep)
    return t


def hf_param_shapes(config: Dinov2Config) -> dict[str, tuple[int, ...]]:
    """The keys and shapes a published HF ``Dinov2Model`` file must hold for ``config``
    (``embeddings.mask_token`` is allowed as well, and ignored)."""
    return {k: shape for k, (_, shape, _) in _param_table(config).items()}


def _canonical_key(key: str) -> str:
    if key.startswith("dinov2."):  # Dinov2ForImageClassification checkpoints
        key = key[len("dinov2."):]
    for pattern, repl in _RENAMES:
        key = re.sub(pattern, repl, key)
    return key


def from_hf_state_dict(
    state_dict: Mapping[str, np.ndarray], config: Dinov2Config, *, source: str = "state dict"
) -> Dinov2:
    """Build a :class:`Dinov2` from an HF ``Dinov2Model`` state dict of arrays.

    Accepts the published key names (``...attention.attention.query.weight``), the names of
    ``transformers`` >= 5 (``...attention.q_proj.weight``) and a ``dinov2.`` prefix (a
    classification checkpoint, whose ``classifier.*`` is ignored).

    Args:
        state_dict: key -> array (NumPy or anything ``np.asarray`` takes).
        config: sizes the weights must match.
        source: what to name in error messages (the file).

    Raises:
        ValueError: naming ``source`` and the key, for a missing, unexpected or mis-shaped one.
    """
    table = _param_table(config)
    weights = {}
    for key, value in state_dict.items():
        canon = _canonical_key(key)
        if canon in _IGNORED or key.startswith("classifier."):
            continue
        if canon not in table:
            raise ValueError(
                f"{source}: unexpected key {key!r}, not part of a Hugging Face transformers "
                f"Dinov2Model of depth {config.depth} (whose keys read like "
                f"{next(iter(table))!r}, 'encoder.layer.0.norm1.weight')"
            )
        weights[canon] = np.asarray(value)
    missing = [k for k in table if k not in weights]
    if missing:
        k = missing[0]
        raise ValueError(
            f"{source}: missing key {k!r} (expected shape {table[k][1]}); {len(missing)} "
            f"missing in all"
        )
    graphdef, state = nnx.split(nnx.eval_shape(lambda: Dinov2(config, rngs=nnx.Rngs(0))))
    flat = dict(nnx.to_flat_state(state))
    for key, (path, shape, convert) in table.items():
        array = weights[key]
        if array.shape != shape:
            raise ValueError(
                f"{source}: key {key!r} has shape {array.shape}, expected {shape} for "
                f"hidden_size={config.hidden_size}, patch_size={config.patch_size}, "
                f"image_size={config.image_size}"
            )
        if not np.issubdtype(array.dtype, np.floating):
            raise ValueError(f"{source}: key {key!r} has dtype {array.dtype}, expected float")
        flat[path] = flat[path].replace(jnp.asarray(convert(array), jnp.float32))
    return nnx.merge(graphdef, nnx.from_flat_state(list(flat.items())))


def read_state_dict(path: str | Path) -> dict[str, np.ndarray]:
    """Read a state dict of float32 arrays from ``model.safetensors`` or a PyTorch
    ``.bin``/``.pth``/``.pt`` file (or a folder holding ``model.safetensors`` or
    ``pytorch_model.bin``, as an HF snapshot). Nothing is downloaded.

    Raises:
        FileNotFoundError: no such file.
        ValueError: an unknown extension, or a file that cannot be read as one.
    """
    path = Path(path)
    if path.is_dir():
        names = ("model.safetensors", "pytorch_model.bin")
        found = [path / n for n in names if (path / n).is_file()]
        if not found:
            raise FileNotFoundError(f"no model.safetensors or pytorch_model.bin in folder {path}")
        path = found[0]
    if not path.is_file():
        raise FileNotFoundError(f"DINOv2 weights file {path} does not exist (weights are never "
                                "downloaded: pass the path of a local copy)")
    if path.suffix == ".safetensors":
        from safetensors.numpy import load_file

        try:
            return {k: np.asarray(v, np.float32) for k, v in load_file(path).items()}
        except Exception as e:  # corrupt header or data
            raise ValueError(f"{path}: not a readable safetensors file ({e})") from e
    if path.suffix in (".bin", ".pth", ".pt"):
        import torch

        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # not a zip/pickle, truncated, or holding arbitrary objects
            raise ValueError(f"{path}: not a readable PyTorch state dict ({e})") from e
        if not isinstance(sd, Mapping):
            raise ValueError(f"{path}: holds a {type(sd).__name__}, expected a state dict")
        out = {}
        for k, v in sd.items():
            if not isinstance(v, torch.Tensor):
                raise ValueError(f"{path}: key {k!r} holds a {type(v).__name__}, not a tensor")
            out[k] = v.detach().to(torch.float32).numpy()
        return out
    raise ValueError(f"{path}: unknown weights format {path.suffix!r}, expected .safetensors, "
                     ".bin, .pth or .pt")


def load_dinov2(path: str | Path, config: Dinov2Config = DINOV2_VITS14) -> Dinov2:
    """Load published HF DINOv2 weights from a local file or snapshot folder into a
    :class:`Dinov2` (see :func:`read_state_dict` and :func:`from_hf_state_dict`)."""
    path = Path(path)
    return from_hf_state_dict(read_state_dict(path), config, source=str(path))
