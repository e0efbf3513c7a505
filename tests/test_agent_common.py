"""eval/agent_common.py: evaluations of the other scenes continue earlier files (``--merge``)
and build their models from training runs before the checkpoints exist
(``--wait-for-models``); their slices are checked in test_push_cubes_eval and
test_push_chain_eval."""

from __future__ import annotations

import argparse
import json

import pytest
import tiny_runs

from scripts import load_script
from wpjax.results import write_results

common = load_script("agent_common", "eval/agent_common.py")

CONFIG = dict(num_problems=2, plan_seed=1, budgets={"children": 8, "sizes": (1, 2)})


def _doc(path, task, config=CONFIG, figures=("f_all.png",)):
    rows = [dict(task=task, problems=2, success_final=0.5)]
    records = [dict(task=task, problem=i) for i in range(2)]
    write_results(path, rows, extra=dict(per_problem=records, figures=list(figures),
                                         config=config))  # fmt: skip


def test_merge_reads_the_earlier_file_and_its_provenance_is_kept(tmp_path):
    out = tmp_path / "push_cubes.json"
    _doc(out, "all")
    args = argparse.Namespace(merge=True, out=out)
    old = common.merge_base(args, dict(CONFIG))  # the tuple compares equal to the stored list
    assert [r["task"] for r in old["per_problem"]] == ["all", "all"]
    merged = common.merged_provenance(old)
    assert len(merged) == 1 and "git_commit" in merged[0]["provenance"]
    # a third run keeps both earlier ones
    assert len(common.merged_provenance(dict(old, merged=merged))) == 2
    # without --merge, or with no file yet, there is nothing to merge
    for a in (argparse.Namespace(merge=False, out=out),
              argparse.Namespace(merge=True, out=tmp_path / "none.json")):
        assert common.merge_base(a, dict(CONFIG)) is None


def test_merge_refuses_other_settings_and_foreign_files(tmp_path):
    out = tmp_path / "push_chain.json"
    _doc(out, 8, config=dict(CONFIG, lengths=[8]))
    args = argparse.Namespace(merge=True, out=out)
    extra = dict(per_problem=[], figures=[], config=dict(CONFIG, lengths=[16], plan_seed=2))
    with pytest.raises(SystemExit, match=r"other settings \(plan_seed differ\)"):
        common.merge_base(args, extra["config"], ignore=("lengths",))
    extra["config"]["plan_seed"] = 1  # only the ignored key differs now
    old = common.merge_base(args, extra["config"], ignore=("lengths",))
    assert old["config"]["lengths"] == [8]
    out.write_text("{not json")
    with pytest.raises(SystemExit, match="not a results document"):
        common.merge_base(args, extra["config"])
    out.write_text(json.dumps({"rows": []}))  # no config
    with pytest.raises(SystemExit, match="not a results document"):
        common.merge_base(args, extra["config"])


def test_models_built_ahead_from_their_runs_match_the_checkpoints_they_export(tmp_path,
                                                                              monkeypatch):
    """``models_ahead`` builds each model from its run's ``config.json`` before any checkpoint
    exists, with the structure, shapes and dtypes the loaders give the exported checkpoints;
    ``wait_for_models`` waits until those are there and says how long it waited."""
    import jax

    from wpjax import prior as prior_lib
    from wpjax import world_model as wm_lib
    from wpjax.rewards import load_encoder

    cfgs, export, args = tiny_runs.make(tmp_path)
    ahead = common.models_ahead(args, deadline=common.now() + 60)
    assert set(ahead) == {"world_model", "prior", "encoder"}
    clock = [0.0]
    monkeypatch.setattr(common, "now", lambda: clock[0])

    def pause(s):  # the trainers end while it waits
        clock[0] += s
        if clock[0] >= 20:
            export()

    monkeypatch.setattr(common, "pause", pause)
    assert common.wait_for_models(args, ahead, deadline=100.0, poll_s=5.0) == 20.0
    loaded = dict(world_model=wm_lib.load(args.world_model), prior=prior_lib.load(args.prior),
                  encoder=load_encoder(args.encoder))  # fmt: skip
    for k, (_, like, _) in ahead.items():
        shapes = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype), t)  # noqa: E731
        assert jax.tree.structure(like) == jax.tree.structure(loaded[k][1])
        assert shapes(like) == shapes(loaded[k][1])
    assert ahead["world_model"][0].config == loaded["world_model"][0].config == \
        cfgs["world_model"].model
    # once they exist, models_ahead builds them from the checkpoints themselves
    assert common.models_ahead(args, deadline=0.0)["prior"][2] == ahead["prior"][2]


def test_waiting_for_models_names_what_is_missing_or_exported_with_another_config(tmp_path,
                                                                                  monkeypatch):
    """A trainer that has not started, checkpoints that do not come, one of another config
    than its run's, and a corrupt run config: each an error that names it."""
    import dataclasses
    import shutil

    from wpjax import config as config_lib

    cfgs, export, args = tiny_runs.make(tmp_path)
    (tmp_path / "prior" / "config.json").unlink()  # this trainer has not started
    clock = [0.0]
    monkeypatch.setattr(common, "now", lambda: clock[0])
    monkeypatch.setattr(common, "pause", lambda s: clock.__setitem__(0, clock[0] + s))
    with pytest.raises(SystemExit, match=r"after 30 s, still no training run's config.json "
                       r"for: prior .*prior/config\.json$"):  # fmt: skip
        common.models_ahead(args, deadline=30.0)
    config_lib.save_json(cfgs["prior"], tmp_path / "prior" / "config.json")  # it starts
    ahead = common.models_ahead(args, deadline=60.0)
    with pytest.raises(SystemExit, match="still no trained checkpoint for: world_model .*, "
                       "prior .*, encoder"):  # fmt: skip
        common.wait_for_models(args, ahead, deadline=90.0)
    wm = cfgs["world_model"].model
    other = dataclasses.replace(wm, denoiser=dataclasses.replace(wm.denoiser, cond_dim=24))
    export(world_model=other)  # a config other than the run's
    with pytest.raises(SystemExit, match="world_model: the config in .* differs from the one "
                       "the agent was compiled for"):  # fmt: skip
        common.wait_for_models(args, ahead, deadline=200.0)
    with (tmp_path / "encoder" / "config.json").open("w") as f:
        f.write("{")  # a corrupt run config is named
    shutil.rmtree(tmp_path / "encoder" / "params")
    with pytest.raises(SystemExit, match="encoder: .*encoder/config.json gives no model config"):
        common.models_ahead(args, deadline=300.0)
