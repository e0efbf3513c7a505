"""The README's main job (``python -m wpjax.agent.plan``): argument checks; the whole run with
the shipped checkpoints is ``slow`` (a few minutes on two cores)."""

import json

import pytest

from wpjax.agent import plan


def test_bad_arguments_are_named(tmp_path, capsys):
    with pytest.raises(SystemExit):
        plan.parse_args(["--warmup", "2"])
    assert "--warmup must be >= 4" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plan.parse_args(["--prior", str(tmp_path)])
    assert "is not a checkpoint" in capsys.readouterr().err
    plan.parse_args(["--progress", str(tmp_path)])  # only checked when it is used
    with pytest.raises(SystemExit):
        plan.parse_args(["--reward", "progress", "--progress", str(tmp_path)])
    assert "--progress" in capsys.readouterr().err
    plan.parse_args(["--encoder", str(tmp_path)])
    with pytest.raises(SystemExit):
        plan.parse_args(["--reward", "latent_masked", "--encoder", str(tmp_path)])
    assert "--encoder" in capsys.readouterr().err


def test_defaults_point_at_the_shipped_checkpoints():
    args = plan.parse_args([])
    assert args.reward == "geometric"
    for p in (args.world_model, args.prior, args.tracker, args.progress, args.encoder):
        assert (p / "config.json").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("reward", ["geometric", "progress", "latent_masked"])
def test_main_job_plans_executes_and_writes_its_files(tmp_path, reward):
    assert plan.main(["--out", str(tmp_path), "--reward", reward]) == 0
    out = json.loads((tmp_path / "plan.json").read_text())
    assert out["reward"] == reward
    assert out["plan_steps"] > 0 and out["executed_steps"] == out["plan_steps"]
    assert {"final_err_cm", "success_5cm", "world_model_end_err_cm"} <= set(out)
    assert (tmp_path / "plan.gif").stat().st_size > 0
