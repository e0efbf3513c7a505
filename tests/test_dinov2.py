"""Tests of the NNX DINOv2 against ``transformers.Dinov2Model`` (random weights), and its loader."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wpjax.nn import count_params
from wpjax.rewards import dinov2 as dv

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
safetensors_torch = pytest.importorskip("safetensors.torch")

# 7x7 pretraining grid, so 56 px (4x4) and 84x112 px (6x8) exercise the interpolation.
TINY = dv.Dinov2Config(hidden_size=64, depth=2, num_heads=4, image_size=98)
TOL = 1e-4


def hf_config(config):
    return transformers.Dinov2Config(
        hidden_size=config.hidden_size,
        num_hidden_layers=config.depth,
        num_attention_heads=config.num_heads,
        mlp_ratio=config.mlp_ratio,
        patch_size=config.patch_size,
        image_size=config.image_size,
        num_channels=config.num_channels,
        layer_norm_eps=config.layer_norm_eps,
    )


@pytest.fixture(scope="module")
def hf_model():
    """A random HF model; every parameter random (LayerNorm and LayerScale too)."""
    torch.manual_seed(0)
    model = transformers.Dinov2Model(hf_config(TINY)).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            one = "norm" in name and name.endswith("weight")
            p.copy_(torch.randn_like(p) * 0.1 + (1.0 if one else 0.0))
    return model


@pytest.fixture(scope="module")
def state_dict(hf_model):
    return {k: v.numpy().copy() for k, v in hf_model.state_dict().items()}


@pytest.fixture(scope="module")
def model(state_dict):
    return dv.from_hf_state_dict(state_dict, TINY)


def images(b, h, w, seed=0):
    return np.random.default_rng(seed).standard_normal((b, h, w, 3)).astype(np.float32)


def hf_tokens(hf_model, x):
    with torch.no_grad():
        out = hf_model(torch.from_numpy(x).permute(0, 3, 1, 2))
    return out.last_hidden_state.numpy(), out.pooler_output.numpy()


def assert_matches_hf(model, hf_model, x):
    ref, _ = hf_tokens(hf_model, x)
    out = np.asarray(model(jnp.asarray(x)))
    assert out.shape == ref.shape
    np.testing.assert_allclose(out, ref, atol=TOL, rtol=0)


def test_tokens_match_transformers_at_pretraining_size(model, hf_model):
    x = images(2, 98, 98)
    ref, pooled = hf_tokens(hf_model, x)
    out = np.asarray(model(jnp.asarray(x)))
    assert out.shape == (2, 1 + 7 * 7, 64)
    assert np.abs(out - ref).max() <= TOL
    np.testing.assert_allclose(np.asarray(model.embed(jnp.asarray(x))), pooled, atol=TOL, rtol=0)
    mean = np.asarray(model.embed(jnp.asarray(x), pool="mean"))
    np.testing.assert_allclose(mean, ref[:, 1:].mean(axis=1), atol=TOL, rtol=0)


@pytest.mark.parametrize("hw", [(56, 56), (84, 112), (60, 71)])
def test_interpolated_position_embeddings_match_transformers(model, hf_model, hw):
    # Smaller, non-square, and not a multiple of 14 (HF drops the partial patches too).
    assert_matches_hf(model, hf_model, images(1, *hw, seed=1))


def test_bicubic_matrix_matches_torch():
    x = np.random.default_rng(2).standard_normal((5, 7)).astype(np.float32)  # [in_h, in_w]
    for out in [(3, 11), (37, 16), (5, 7)]:
        ref = torch.nn.functional.interpolate(
            torch.from_numpy(x)[None, None], size=out, mode="bicubic", align_corners=False
        )[0, 0].numpy()
        got = dv.bicubic_matrix(5, out[0]) @ x @ dv.bicubic_matrix(7, out[1]).T
        np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)


def test_published_key_names_and_prefix_are_accepted(model, hf_model, tmp_path):
    # save_pretrained writes the published names (attention.attention.query, ...).
    hf_model.save_pretrained(tmp_path)
    x = jnp.asarray(images(1, 98, 98))
    ref = model(x)
    for path in (tmp_path, tmp_path / "model.safetensors"):
        np.testing.assert_allclose(dv.load_dinov2(path, TINY)(x), ref, atol=1e-6, rtol=0)
    published = dv.read_state_dict(tmp_path / "model.safetensors")
    assert "encoder.layer.0.attention.attention.query.weight" in published
    prefixed = {f"dinov2.{k}": v for k, v in published.items()}
    prefixed["classifier.weight"] = np.zeros((10, 128), np.float32)
    np.testing.assert_allclose(dv.from_hf_state_dict(prefixed, TINY)(x), ref, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", ["pytorch_model.bin", "weights.pth"])
def test_torch_state_dict_round_trip(model, hf_model, tmp_path, name):
    torch.save(hf_model.state_dict(), tmp_path / name)
    loaded = dv.load_dinov2(tmp_path / name, TINY)
    assert_matches_hf(loaded, hf_model, images(1, 56, 70, seed=3))


def test_safetensors_round_trip(hf_model, tmp_path):
    tensors = {k: v.contiguous() for k, v in hf_model.state_dict().items()}
    safetensors_torch.save_file(tensors, tmp_path / "model.safetensors")
    loaded = dv.load_dinov2(tmp_path / "model.safetensors", TINY)
    assert_matches_hf(loaded, hf_model, images(1, 98, 98, seed=4))


def test_missing_file_names_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.safetensors"):
        dv.load_dinov2(tmp_path / "nothere.safetensors", TINY)
    with pytest.raises(FileNotFoundError, match="no model.safetensors"):
        dv.load_dinov2(tmp_path, TINY)


@pytest.mark.parametrize("name", ["model.safetensors", "pytorch_model.bin"])
def test_corrupt_file_names_the_path(tmp_path, name):
    (tmp_path / name).write_bytes(b"\x13\x00\x00\x00\x00\x00\x00\x00{not json or a zip")
    with pytest.raises(ValueError, match=name):
        dv.load_dinov2(tmp_path / name, TINY)


def test_unknown_extension(tmp_path):
    (tmp_path / "w.npz").write_bytes(b"")
    with pytest.raises(ValueError, match=r"w\.npz.*unknown weights format"):
        dv.load_dinov2(tmp_path / "w.npz", TINY)


def test_missing_key_names_key_and_shape(state_dict, tmp_path):
    drop = "encoder.layer.1.mlp.fc1.weight"
    sd = {k: torch.from_numpy(v) for k, v in state_dict.items() if k != drop}
    path = tmp_path / "pytorch_model.bin"
    torch.save(sd, path)
    with pytest.raises(ValueError, match=r"pytorch_model\.bin.*encoder\.layer\.1\.mlp\.fc1\.weight"
                       r".*\(256, 64\)"):
        dv.load_dinov2(path, TINY)


def test_wrong_shape_names_key_and_both_shapes(state_dict):
    # Weights pretrained at 518 px do not fit a config that says 98 px.
    sd = dict(state_dict, **{"embeddings.position_embeddings": np.zeros((1, 1370, 64), np.float32)})
    with pytest.raises(ValueError, match=r"position_embeddings.*\(1, 1370, 64\).*\(1, 50, 64\)"):
        dv.from_hf_state_dict(sd, TINY, source="my.safetensors")
    key = "encoder.layer.1.attention.attention.query.weight"
    sd = dict(state_dict, **{key: np.zeros((64, 32), np.float32)})
    with pytest.raises(ValueError, match=r"query\.weight.*\(64, 32\).*\(64, 64\)"):
        dv.from_hf_state_dict(sd, TINY)


def test_unexpected_key(state_dict):
    sd = dict(state_dict, **{"encoder.layer.2.norm1.weight": np.ones(64, np.float32)})
    with pytest.raises(ValueError, match=r"unexpected key 'encoder\.layer\.2\.norm1\.weight'"):
        dv.from_hf_state_dict(sd, TINY)


@pytest.mark.parametrize(
    ("config", "params"), [(dv.DINOV2_VITS14, 22_056_192), (dv.DINOV2_VITB14, 86_579_712)]
)
def test_presets_match_transformers_shapes(config, params):
    assert (config.patch_size, config.image_size, config.grid_size) == (14, 518, 37)
    assert (config.depth, config.mlp_hidden) == (12, 4 * config.hidden_size)
    with torch.device("meta"):  # no memory, no initialisation
        ref = transformers.Dinov2Model(hf_config(config))
    shapes = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
    shapes = {dv._canonical_key(k): s for k, s in shapes.items() if k != "embeddings.mask_token"}
    assert shapes == dv.hf_param_shapes(config)
    abstract = nnx.eval_shape(lambda: dv.Dinov2(config, rngs=nnx.Rngs(0)))
    # The published counts include the unused mask token (22.06M, 86.58M).
    assert count_params(abstract) == params == ref.num_parameters() - config.hidden_size
    graphdef, state = nnx.split(abstract)
    x = jax.ShapeDtypeStruct((2, 224, 224, 3), jnp.float32)
    out = jax.eval_shape(lambda s, x: nnx.merge(graphdef, s)(x), state, x)
    assert out.shape == (2, 1 + 16 * 16, config.hidden_size)


def test_preprocess():
    mean = np.round(np.asarray(dv.IMAGENET_MEAN) * 255).astype(np.uint8)
    frames = np.broadcast_to(mean, (2, 32, 48, 3))
    x = dv.preprocess(jnp.asarray(frames), size=56)
    assert x.shape == (2, 56, 56, 3) and x.dtype == jnp.float32
    assert float(jnp.abs(x).max()) < 0.01
    floats = dv.preprocess(jnp.asarray(frames, jnp.float32) / 255.0, size=(42, 28))
    assert floats.shape == (2, 42, 28, 3)
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        dv.preprocess(jnp.zeros((32, 32, 3)))


def test_encoder_is_pure_jittable_and_differentiable(model):
    encode, params = dv.encoder(model, pool="cls", size=56)
    frames = jnp.asarray(np.random.default_rng(5).uniform(size=(2, 32, 32, 3)), jnp.float32)
    emb = jax.jit(encode)(params, frames)
    assert emb.shape == (2, 64)
    direct = model.embed(dv.preprocess(frames, 56))
    np.testing.assert_allclose(emb, direct, atol=1e-5, rtol=0)
    grad = jax.jit(jax.grad(lambda x: jnp.sum(encode(params, x) ** 2)))(frames)
    assert grad.shape == frames.shape
    assert bool(jnp.all(jnp.isfinite(grad))) and float(jnp.abs(grad).max()) > 0


def test_bad_inputs(model):
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        model(jnp.zeros((1, 3, 56, 56)))
    with pytest.raises(ValueError, match="at least 14x14"):
        model(jnp.zeros((1, 10, 56, 3)))
    with pytest.raises(ValueError, match="pool"):
        model.embed(jnp.zeros((1, 56, 56, 3)), pool="max")
    with pytest.raises(ValueError, match="divisible"):
        dv.Dinov2Config(hidden_size=64, num_heads=5)
