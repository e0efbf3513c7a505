"""eval/agent_common.py: evaluations of the other scenes run in parts (``--merge``)."""

from __future__ import annotations

import argparse
import json

import pytest

from scripts import load_script
from wpjax.results import write_results

common = load_script("agent_common", "eval/agent_common.py")

CONFIG = dict(num_problems=2, plan_seed=1, budgets={"children": 8, "sizes": (1, 2)})


def _doc(path, task, config=CONFIG, figures=("f_all.png",)):
    rows = [dict(task=task, problems=2, success_final=0.5)]
    records = [dict(task=task, problem=i) for i in range(2)]
    write_results(path, rows, extra=dict(per_problem=records, figures=list(figures),
                                         config=config))  # fmt: skip


def test_merge_keeps_the_other_tasks_rows_records_and_figures(tmp_path):
    out = tmp_path / "push_cubes.json"
    _doc(out, "all")
    args = argparse.Namespace(merge=True, out=out)
    new_rows = [dict(task="one", problems=2, success_final=0.0)]
    extra = dict(per_problem=[dict(task="one", problem=0)], figures=["f_one.png"],
                 config=dict(CONFIG))  # the tuple compares equal to the stored list
    old = common.merge_base(args, extra["config"])
    rows, merged = common.merge_earlier(old, new_rows, extra, "task")
    assert [r["task"] for r in rows] == ["all", "one"]
    assert [r["task"] for r in merged["per_problem"]] == ["all", "all", "one"]
    assert merged["figures"] == ["f_all.png", "f_one.png"]
    assert merged["merged"][0]["methods"] == ["all"]
    assert "git_commit" in merged["merged"][0]["provenance"]
    # a task run again replaces its rows
    again, m2 = common.merge_earlier(old, [dict(task="all", problems=2)],
                                     dict(per_problem=[], figures=[], config=dict(CONFIG)),
                                     "task")  # fmt: skip
    assert again == [dict(task="all", problems=2)] and m2["per_problem"] == []
    # without --merge, or with no file yet, there is nothing to merge and nothing changes
    for a in (argparse.Namespace(merge=False, out=out),
              argparse.Namespace(merge=True, out=tmp_path / "none.json")):
        assert common.merge_base(a, extra["config"]) is None
    assert common.merge_earlier(None, new_rows, extra, "task") == (new_rows, extra)


def test_merge_refuses_other_settings_and_foreign_files(tmp_path):
    out = tmp_path / "push_chain.json"
    _doc(out, 8, config=dict(CONFIG, lengths=[8]))
    args = argparse.Namespace(merge=True, out=out)
    extra = dict(per_problem=[], figures=[], config=dict(CONFIG, lengths=[16], plan_seed=2))
    with pytest.raises(SystemExit, match=r"other settings \(plan_seed differ\)"):
        common.merge_base(args, extra["config"], ignore=("lengths",))
    extra["config"]["plan_seed"] = 1  # only the ignored key differs now
    old = common.merge_base(args, extra["config"], ignore=("lengths",))
    rows, _ = common.merge_earlier(old, [dict(task=16)], extra, "task")
    assert [r["task"] for r in rows] == [8, 16]
    out.write_text("{not json")
    with pytest.raises(SystemExit, match="not a results document"):
        common.merge_base(args, extra["config"])
    out.write_text(json.dumps({"rows": []}))  # no config
    with pytest.raises(SystemExit, match="not a results document"):
        common.merge_base(args, extra["config"])
