"""eval/world_model_fidelity.py end to end on the shipped world model (a 2-step rollout), and
its sampler overrides."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from scripts import load_script

fidelity = load_script("world_model_fidelity", "eval/world_model_fidelity.py")


@pytest.fixture(scope="module")
def play64(tmp_path_factory):
    from wpjax.data.generate import generate_play

    return generate_play("push_t", tmp_path_factory.mktemp("play64") / "push_t",
                         hours=20 * 2 * 0.18 / 3600, seed=5, envs=2, chunk=20,
                         progress=False)  # fmt: skip


def _run(data, out, *extra):
    return fidelity.main(["--params", "checkpoints/world_model_push_t", "--data", str(data),
                          "--episodes", "2", "--steps", "2", "--gif-episodes", "1",
                          "--out", str(out), *extra])  # fmt: skip


def test_writes_per_step_rows_figures_and_the_sampler(play64, tmp_path):
    out = tmp_path / "fid.json"
    assert _run(play64, out) == 0
    doc = json.loads(out.read_text())
    steps = [r for r in doc["rows"] if r["what"] == "step"]
    assert [r["step"] for r in steps] == [1, 2]
    for r in steps:
        assert r["psnr_db_median"] > 15.0  # one or two steps of the shipped model
        assert r["pos_err_cm_median"] is not None and r["pos_err_cm_median"] < 5.0
        assert r["meas_pos_err_cm_median"] < 1.0  # the measurement against recorded poses
    assert not [r for r in doc["rows"] if r["what"] == "target"]  # steps 16, 64 not reached
    assert doc["sampler"] == {"sampler": "euler", "num_steps": 3, "init_noise": "unit",
                              "sigma_min": 0.002}  # the checkpoint's own
    assert len(doc["window_starts"]) == 2
    windows = [r for r in doc["rows"] if r["what"] == "window"]
    assert [r["start"] for r in windows] == doc["window_starts"]
    assert all(r["pos_err_cm_step2"] is not None for r in windows)
    motion = [r for r in doc["rows"] if r["what"] == "by_motion"]
    assert [(r["motion"], r["windows"]) for r in motion] == [("less", 1), ("more", 1)]
    for f in doc["figures"]:
        assert (tmp_path / "figures" / f.split("/")[-1]).is_file(), f


def test_sampler_overrides_reach_the_model_and_are_checked(play64, tmp_path):
    from wpjax.diffusion import num_network_calls
    from wpjax.world_model import load, with_sampler

    wm, _ = load("checkpoints/world_model_push_t")
    with pytest.warns(UserWarning, match="offset_noise"):  # the shipped model's offset noise
        heun = with_sampler(wm, "heun", 2)
    assert (heun.config.edm.sampler, heun.config.edm.num_steps) == ("heun", 2)
    assert num_network_calls(heun.config.edm) == 3
    assert with_sampler(wm, None, None).config == wm.config
    assert with_sampler(wm, None, 6).config.edm.sampler == "euler"
    edm = with_sampler(wm, "heun", None, "sigma_max", 0.3).config.edm
    assert (edm.sampler, edm.num_steps, edm.init_noise, edm.sigma_min) == ("heun", 3,
                                                                           "sigma_max", 0.3)
    with pytest.raises(ValueError, match="init_noise"):
        with_sampler(wm, None, None, "gaussian")
    with pytest.raises(ValueError, match="num_steps"):
        with_sampler(wm, None, 0)
    with pytest.raises(SystemExit, match="num_steps"):  # before any rollout
        _run(play64, tmp_path / "bad.json", "--num-steps", "0")
    assert not (tmp_path / "bad.json").exists()


def test_fixed_windows_file_gives_the_same_result_as_the_data(play64, tmp_path, capsys):
    """``--save-windows`` writes the drawn windows; ``--windows`` evaluates on them without the
    dataset and gives the numbers of the run from the dataset; a bad or mismatched file is
    refused naming what is wrong, before anything is written."""
    import numpy as np

    f = tmp_path / "windows" / "w.npz"
    split = ["--held-out-fraction", "0.5", "--split-seed", "0"]
    assert _run(play64, tmp_path / "unused.json", *split, "--save-windows", str(f)) == 0
    assert "wrote" in capsys.readouterr().out and not (tmp_path / "unused.json").exists()
    direct, fixed = tmp_path / "direct.json", tmp_path / "fixed.json"
    assert _run(play64, direct, *split) == 0
    assert fidelity.main(["--params", "checkpoints/world_model_push_t", "--windows", str(f),
                          "--episodes", "2", "--steps", "2", "--gif-episodes", "0",
                          "--out", str(fixed)]) == 0  # fmt: skip
    a, b = json.loads(direct.read_text()), json.loads(fixed.read_text())
    assert a["rows"] == b["rows"] and a["window_starts"] == b["window_starts"]
    assert b["windows_file"]["path"].endswith("w.npz") and b["windows_file"]["digest"]
    assert b["episodes_from"] == a["episodes_from"]
    cut = tmp_path / "cut.json"  # the same rollouts, the T measured without faint pixels
    assert fidelity.main(["--params", "checkpoints/world_model_push_t", "--windows", str(f),
                          "--episodes", "2", "--steps", "2", "--gif-episodes", "0",
                          "--min-coverage", "0.2", "--out", str(cut)]) == 0  # fmt: skip
    c = json.loads(cut.read_text())
    assert b["min_coverage"] == 0.0 and c["min_coverage"] == 0.2
    fv = tmp_path / "fv.json"  # one-pass group-norm statistics: the same network, recorded
    assert fidelity.main(["--params", "checkpoints/world_model_push_t", "--windows", str(f),
                          "--episodes", "2", "--steps", "2", "--gif-episodes", "0",
                          "--fast-variance", "--out", str(fv)]) == 0  # fmt: skip
    v = json.loads(fv.read_text())
    assert b["fast_variance"] is False and v["fast_variance"] is True
    first = [next(r for r in d["rows"] if r["what"] == "step" and r["step"] == 1)
             for d in (b, v)]  # fmt: skip
    assert abs(first[0]["psnr_db_median"] - first[1]["psnr_db_median"]) < 3.0
    steps = [[r["psnr_db_median"] for r in d["rows"] if r["what"] == "step"] for d in (b, c)]
    assert steps[0] == steps[1]
    from wpjax.data import load_dataset, train_test_split_episodes

    ds = load_dataset(play64)
    _, held = train_test_split_episodes(ds.num_episodes, 0.5, 0)
    ends = np.cumsum(ds.episode_lengths)
    assert set(np.searchsorted(ends, a["window_starts"], side="right")) <= set(held.tolist())

    def refused(path, match, *extra):
        with pytest.raises(SystemExit, match=match):
            fidelity.main(["--params", "checkpoints/world_model_push_t", "--windows", str(path),
                           "--episodes", "2", "--steps", "2", *extra,
                           "--out", str(tmp_path / "bad.json")])  # fmt: skip
        assert not (tmp_path / "bad.json").exists()

    refused(f, r"holds 2 windows of 2 steps, not 2 of 3", "--steps", "3")
    with pytest.raises(SystemExit):
        fidelity.main(["--params", "checkpoints/world_model_push_t", "--windows", str(f),
                       "--min-coverage", "1.5", "--out", str(tmp_path / "bad.json")])
    assert "--min-coverage must be in [0, 1), got 1.5" in capsys.readouterr().err
    refused(f, r"holds 2 windows of 2 steps, not 3 of 2", "--episodes", "3")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    refused(junk, "not a readable window file")
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    for key, value, match in (("history", 2, "needs 4"), ("format", "x", "not a window file")):
        bad = tmp_path / f"bad_{key}.npz"
        np.savez(bad, **dict(arrays, meta=np.array(json.dumps(dict(meta, **{key: value})))))
        refused(bad, match)
    nan = tmp_path / "nan.npz"
    acts = arrays["actions"].copy()
    acts[0, 0, 0] = np.nan
    np.savez(nan, **dict(arrays, actions=acts))
    refused(nan, "finite actions")
    # a run that trained on a window's episode refuses the file
    run = tmp_path / "run"
    run.mkdir()
    (run / "params").symlink_to(Path("checkpoints/world_model_push_t").resolve())
    (run / "split.json").write_text(json.dumps({"dataset": str(play64),
                                                "train_episodes": held.tolist(),
                                                "held_out_episodes": []}))  # fmt: skip
    with pytest.raises(SystemExit, match="that .* trained on"):
        fidelity.main(["--run", str(run), "--windows", str(f), "--episodes", "2", "--steps",
                       "2", "--out", str(tmp_path / "bad.json")])  # fmt: skip
    assert not (tmp_path / "bad.json").exists()
    # a corrupt split.json, or one without the episode list, is refused naming the file
    for text, match in (("{not json", "not a readable split.json"),
                        (json.dumps({"dataset": str(play64)}), "no list 'train_episodes'")):
        (run / "split.json").write_text(text)
        with pytest.raises(SystemExit, match=match):
            fidelity.main(["--run", str(run), "--windows", str(f), "--episodes", "2",
                           "--steps", "2", "--out", str(tmp_path / "bad.json")])  # fmt: skip
        assert not (tmp_path / "bad.json").exists()
    (run / "split.json").write_text("{not json")
    with pytest.raises(SystemExit, match="not a readable split.json"):
        fidelity.main(["--run", str(run), "--episodes", "2", "--steps", "2",
                       "--out", str(tmp_path / "bad.json")])  # fmt: skip
    assert b["provenance"]["command"].startswith("python ")
    with pytest.raises(SystemExit):
        fidelity.parse_args(["--params", "x", "--windows", str(f), "--data", str(play64)])
    assert "drop --data" in capsys.readouterr().err


def test_window_rows_group_the_windows_by_how_far_the_true_t_moved():
    """Per-window errors at step 16 and the last step, the true T's largest displacement and
    turn from the context; the half of the windows that moves least against the rest; a
    missing T gives null, not inf."""
    import numpy as np

    n, t = 4, 20
    pos = np.tile(np.arange(1.0, t + 1.0), (n, 1)) * np.arange(1.0, n + 1.0)[:, None]  # cm
    yaw = pos / 100.0
    psnr = np.full((n, t), 30.0)
    pos[2, -1] = np.inf  # window 2 lost the T at the last step
    context = np.zeros((n, 1, 3))
    true = np.zeros((n, t, 3))
    true[1, 5, 0] = 0.05  # window 1: the T is pushed 5 cm at step 6, then back
    true[3, :, 1] = 0.02  # window 3: 2 cm
    true[2, :, 2] = 0.5  # window 2: turned only
    rows = fidelity.window_rows(np.array([7, 8, 9, 10]), pos, yaw, psnr, context, true)
    win = [r for r in rows if r["what"] == "window"]
    assert [r["start"] for r in win] == [7, 8, 9, 10]
    assert win[0]["pos_err_cm_step16"] == 16.0 and win[0]["pos_err_cm_step20"] == 20.0
    assert win[2]["pos_err_cm_step20"] is None and win[2]["yaw_err_rad_step20"] == 0.6
    assert win[1]["t_moved_cm"] == pytest.approx(5.0) and win[2]["t_turned_rad"] == 0.5
    less, more = (r for r in rows if r["what"] == "by_motion")
    assert (less["motion"], less["windows"], more["windows"]) == ("less", 2, 2)
    assert (less["t_moved_cm_min"], less["t_moved_cm_max"]) == (0.0, 0.0)  # windows 0 and 2
    assert more["t_moved_cm_min"] == pytest.approx(2.0) and more["t_moved_cm_max"] == 5.0
    assert less["pos_err_cm_step16_median"] in (16.0, 48.0)  # nearest-rank median of two
    assert more["pos_err_cm_step16_median"] in (32.0, 64.0)
