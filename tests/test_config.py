"""Typed configs: command-line overrides, errors, JSON round trips and config files."""

from __future__ import annotations

import dataclasses
import json

import pytest

from wpjax import config as C
from wpjax.train_loop import WorldModelTrainConfig


@dataclasses.dataclass(frozen=True)
class Inner:
    a: int = 1
    b: float = 0.5
    flag: bool = False
    name: str = "x"
    sizes: tuple[int, ...] = (8, 8)
    pair: tuple[float, float] = (-1.0, 1.0)
    maybe: int | None = None
    mask: tuple[bool, ...] | None = None

    def __post_init__(self):
        if self.a < 0:
            raise ValueError(f"a must be >= 0, got {self.a}")


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    steps: int = 10
    max_minutes: float | None = None


def test_overrides_convert_by_field_type():
    cfg = C.apply_overrides(
        Outer(),
        [
            "steps=5",
            "inner.b=1e-3",
            "inner.flag=true",
            "inner.name=hello world",
            "inner.sizes=(16, 32,64)",
            "inner.pair=0,2",
            "inner.maybe=3",
            "inner.mask=[true, false]",
            "max_minutes=12.5",
        ],
    )
    assert cfg.steps == 5 and cfg.inner.b == 1e-3 and isinstance(cfg.inner.b, float)
    assert cfg.inner.flag is True and cfg.inner.name == "hello world"
    assert cfg.inner.sizes == (16, 32, 64) and cfg.inner.pair == (0.0, 2.0)
    assert cfg.inner.maybe == 3 and cfg.inner.mask == (True, False) and cfg.max_minutes == 12.5
    assert Outer().steps == 10  # frozen originals are untouched
    cfg = C.apply_overrides(cfg, ["inner.maybe=none", "max_minutes=null", "inner.sizes=()"])
    assert cfg.inner.maybe is None and cfg.max_minutes is None and cfg.inner.sizes == ()
    for text, value in [("0", False), ("yes", True), ("OFF", False)]:
        assert C.apply_overrides(Outer(), [f"inner.flag={text}"]).inner.flag is value


@pytest.mark.parametrize(
    "override, match",
    [
        ("stepz=3", r"unknown config key 'stepz'.*did you mean steps"),
        ("inner.sizez=1", r"unknown config key 'inner.sizez'.*inner.sizes"),
        ("inr.a=1", r"unknown config key 'inr.a'.*inner.a"),
        ("nothing_like_it=1", r"unknown config key 'nothing_like_it' in Outer$"),
        ("steps.x=1", r"unknown config key 'steps.x'"),
    ],
)
def test_unknown_keys_name_close_matches(override, match):
    with pytest.raises(C.ConfigError, match=match):
        C.apply_overrides(Outer(), [override])


@pytest.mark.parametrize(
    "override, match",
    [
        ("steps=abc", r"steps: expected int, got 'abc'"),
        ("steps=1.5", r"steps: expected int"),
        ("inner.b=fast", r"inner.b: expected float"),
        ("inner.flag=maybe", r"inner.flag: expected bool.*true or false"),
        ("inner.pair=1,2,3", r"inner.pair: .*2 comma-separated values"),
        ("inner.sizes=8,x", r"inner.sizes: expected int, got 'x'"),
        ("steps=none", r"steps: expected int"),
        ("inner=3", r"inner is a section of 8 keys"),
        ("inner.a=-1", r"inner.a=-1: a must be >= 0"),
        ("steps", r"not of the form key=value"),
        ("=3", r"not of the form key=value"),
    ],
)
def test_bad_values_raise_clear_errors(override, match):
    with pytest.raises(C.ConfigError, match=match):
        C.apply_overrides(Outer(), [override])


def test_json_round_trip_and_strict_from_dict(tmp_path):
    cfg = C.apply_overrides(Outer(), ["inner.sizes=1,2,3", "inner.maybe=4", "max_minutes=2"])
    d = C.to_dict(cfg)
    assert d["inner"]["sizes"] == [1, 2, 3]
    assert C.from_dict(Outer, json.loads(json.dumps(d))) == cfg
    assert C.from_dict(Outer, {"steps": 3}) == Outer(steps=3)  # missing keys: defaults
    assert C.from_dict(Outer, {"max_minutes": 2}).max_minutes == 2.0  # int for a float field
    with pytest.raises(C.ConfigError, match=r"unknown config key 'sizez'.*sizes"):
        C.from_dict(Outer, {"inner": {"sizez": [1]}})
    with pytest.raises(C.ConfigError, match=r"inner.flag: expected bool"):
        C.from_dict(Outer, {"inner": {"flag": "yes"}})
    with pytest.raises(C.ConfigError, match=r"inner.pair: expected 2 values"):
        C.from_dict(Outer, {"inner": {"pair": [1.0]}})
    path = C.save_json(cfg, tmp_path / "run" / "config.json")
    assert C.load_json(Outer, path) == cfg
    assert [p.name for p in path.parent.iterdir()] == ["config.json"]  # no temporary left
    path.write_text("{not json")
    with pytest.raises(C.ConfigError, match="config.json: cannot read"):
        C.load_json(Outer, path)
    assert C.diff(cfg, Outer()) == ["inner.maybe", "inner.sizes", "max_minutes"]


def test_load_config_files_by_name_and_path(tmp_path):
    tiny = C.load_config("world_model_tiny")
    assert isinstance(tiny, WorldModelTrainConfig) and tiny.data.resolution == 16
    assert C.load_config(C.CONFIG_DIR / "world_model_tiny.py") == tiny
    push_t = C.load_config("configs/world_model_push_t.py")
    assert push_t.model.denoiser.levels == (64, 64, 64, 64) and push_t.data.resolution == 64
    assert push_t.model.denoiser.dtype == "bfloat16" and push_t.optim.lr == 1e-4
    assert push_t.model.denoiser.fast_variance  # DenoiserConfig's default is off
    for cfg in (tiny, push_t):  # the real configs survive JSON
        assert C.from_dict(WorldModelTrainConfig, json.loads(json.dumps(C.to_dict(cfg)))) == cfg
    with pytest.raises(C.ConfigError, match=r"not found.*world_model_tiny"):
        C.load_config("world_model_tinyy")
    bad = tmp_path / "bad.py"
    bad.write_text("X = 1\n")
    with pytest.raises(C.ConfigError, match="defines neither CONFIG nor config"):
        C.load_config(bad)
    fn = tmp_path / "fn.py"
    fn.write_text(
        "from wpjax.train_loop import LoopConfig\n\ndef config():\n    return LoopConfig()\n"
    )
    assert C.load_config(fn).steps == 1000


def test_overrides_of_the_real_world_model_config():
    cfg = C.apply_overrides(
        C.load_config("world_model_tiny"),
        [
            "model.denoiser.levels=8,16",
            "model.denoiser.dtype=bfloat16",
            "model.denoiser.attention_levels=true,false",
            "model.edm.clamp_range=-1,1",
            "train.max_minutes=1.5",
            "optim.schedule=cosine",
        ],
    )
    assert cfg.model.denoiser.levels == (8, 16) and cfg.model.denoiser.dtype == "bfloat16"
    assert cfg.model.denoiser.attention_levels == (True, False)
    assert cfg.train.max_minutes == 1.5 and cfg.optim.schedule == "cosine"
    with pytest.raises(C.ConfigError, match=r"model.denoiser.dtype=float16: .*float32 or bfl"):
        C.apply_overrides(cfg, ["model.denoiser.dtype=float16"])
    with pytest.raises(C.ConfigError, match=r"optim.schedule=linear: schedule must be"):
        C.apply_overrides(cfg, ["optim.schedule=linear"])
    with pytest.raises(C.ConfigError, match=r"did you mean train.steps"):
        C.apply_overrides(cfg, ["train.step=3"])
    assert "model.denoiser.levels" in C.all_keys(cfg) and "train.seed" in C.all_keys(cfg)


def test_every_shipped_config_file_loads_and_survives_json():
    files = sorted(p for p in C.CONFIG_DIR.glob("*.py") if p.stem != "__init__")
    assert len(files) >= 20
    for path in files:
        cfg = C.load_config(path)
        assert C.from_dict(type(cfg), json.loads(json.dumps(C.to_dict(cfg)))) == cfg, path.stem


@pytest.mark.parametrize("scene, objects", [
    ("push_cubes", ["cube_red", "cube_green", "cube_yellow"]),
    ("push_chain", ["chain"]),
])  # fmt: skip
def test_scene_priors_key_the_pusher_and_that_scenes_objects(scene, objects):
    from wpjax.sim.scenes import OBJECT_COLOURS, PUSHER

    push_t = C.load_config("prior_push_t")
    cfg = C.load_config(f"prior_{scene}")
    keys = [tuple(cfg.model.net.colour_keys[i:i + 3])
            for i in range(0, len(cfg.model.net.colour_keys), 3)]  # fmt: skip
    assert keys == [PUSHER] + [OBJECT_COLOURS[o] for o in objects]
    # everything else is push-T's prior, but push-cubes' stops at 8,000 steps (its held-out
    # loss rose after 5,000-6,000 in three GPU runs)
    assert cfg.train.steps == (8_000 if scene == "push_cubes" else push_t.train.steps)
    net = dataclasses.replace(cfg.model.net, colour_keys=push_t.model.net.colour_keys)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, net=net),
                              train=dataclasses.replace(cfg.train, steps=push_t.train.steps))
    assert cfg == push_t
