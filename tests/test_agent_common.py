"""eval/agent_common.py: evaluations of the other scenes continue earlier files (``--merge``);
their slices are checked in test_push_cubes_eval and test_push_chain_eval."""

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
