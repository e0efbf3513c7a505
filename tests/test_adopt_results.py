"""scripts/adopt_results.py: a result that came back from the GPU machine, with its figure
paths moved to eval/results/figures, its provenance naming the GPU call, and bad input refused
before anything is written."""

from __future__ import annotations

import json

import pytest

from scripts import load_script

adopt = load_script("adopt_results", "scripts/adopt_results.py")


def returned(tmp_path):
    back = tmp_path / "back"
    back.mkdir()
    (back / "push_t_table_a.png").write_bytes(b"png-a")
    (back / "push_t_table_b.png").write_bytes(b"png-b")
    doc = {"provenance": {"command": "python eval/push_t_table.py --out runs/table/t.json"},
           "rows": [{"method": "a", "success_5cm": 0.5,
                     "figure": "runs/table/figures/push_t_table_a.png"}],
           "figures": ["runs/table/figures/push_t_table_a.png",
                       "runs/table/figures/push_t_table_b.png"],
           "notes": "runs/table/figures/push_t_table_a.png is left alone outside figure keys"}
    src = back / "t.json"
    src.write_text(json.dumps(doc))
    (back / "t.md").write_text("| method | 5 cm |\n|---|---|\n| a | 50% |\n")
    return src, back, doc


def test_adopt_moves_figures_and_names_the_gpu_call(tmp_path):
    src, back, doc = returned(tmp_path)
    dest = tmp_path / "eval" / "results" / "t.json"
    names = adopt.adopt(src, dest, "bash scripts/gpu_jobs.sh $OUT 585 table", back,
                        {"status_note": "slice 0"}, tmp_path)  # fmt: skip
    assert names == ["push_t_table_a.png", "push_t_table_b.png"]
    got = json.loads(dest.read_text())
    assert got["figures"] == ["eval/results/figures/push_t_table_a.png",
                              "eval/results/figures/push_t_table_b.png"]  # fmt: skip
    assert got["rows"][0]["figure"] == "eval/results/figures/push_t_table_a.png"
    assert got["rows"][0]["success_5cm"] == 0.5 and got["notes"] == doc["notes"]
    assert got["provenance"]["command"] == ("bash scripts/gpu_jobs.sh $OUT 585 table, which "
                                            "ran: " + doc["provenance"]["command"])
    assert got["provenance"]["status_note"] == "slice 0"
    figs = tmp_path / "eval" / "results" / "figures"
    assert (figs / "push_t_table_b.png").read_bytes() == b"png-b"
    assert dest.read_text().startswith('{\n  "provenance"')  # indent 2, as write_results
    assert dest.with_suffix(".md").read_text() == (back / "t.md").read_text()
    # adopting the adopted file again does not prefix the command twice
    adopt.adopt(dest, tmp_path / "eval" / "results" / "u.json",
                "bash scripts/gpu_jobs.sh $OUT 585 table", None, {}, tmp_path)  # fmt: skip
    again = json.loads((tmp_path / "eval" / "results" / "u.json").read_text())
    assert again["provenance"]["command"] == got["provenance"]["command"]
    # adopting a later run over the adopted file keeps its notes unless --note replaces them
    dest_doc = json.loads(dest.read_text())
    dest_doc["provenance"]["paths_note"] = "copied from runs/table"
    dest.write_text(json.dumps(dest_doc))
    adopt.adopt(src, dest, None, back, {"status_note": "slices 0-1"}, tmp_path)
    later = json.loads(dest.read_text())["provenance"]
    assert later["paths_note"] == "copied from runs/table" and later["status_note"] == "slices 0-1"


def test_without_command_the_recorded_call_names_it(tmp_path):
    src, back, doc = returned(tmp_path)
    call = "METHODS=mcts_a bash scripts/gpu_jobs.sh $OUT 585 table"
    doc["provenance"]["call"] = call
    src.write_text(json.dumps(doc))
    dest = tmp_path / "eval" / "results" / "t.json"
    adopt.adopt(src, dest, None, back, {}, tmp_path)
    prov = json.loads(dest.read_text())["provenance"]
    assert prov["command"] == f"{call}, which ran: {doc['provenance']['command']}"
    assert prov["call"] == call
    # --command, where given, still names it
    adopt.adopt(src, dest, "bash scripts/gpu_jobs.sh $OUT 100 table", back, {}, tmp_path)
    prov = json.loads(dest.read_text())["provenance"]
    assert prov["command"].startswith("bash scripts/gpu_jobs.sh $OUT 100 table, which ran: ")


def test_bad_input_is_refused_and_nothing_is_written(tmp_path, capsys):
    src, back, _ = returned(tmp_path)
    dest = tmp_path / "eval" / "results" / "t.json"
    (back / "push_t_table_b.png").unlink()
    with pytest.raises(SystemExit, match=r"lacks \['push_t_table_b.png'\]"):
        adopt.adopt(src, dest, None, back, {}, tmp_path)
    with pytest.raises(SystemExit, match="give --figures"):
        adopt.adopt(src, dest, None, None, {}, tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SystemExit, match="not a readable JSON"):
        adopt.adopt(bad, dest, None, None, {}, tmp_path)
    bad.write_text(json.dumps({"rows": []}))
    with pytest.raises(SystemExit, match="no provenance"):
        adopt.adopt(bad, dest, None, None, {}, tmp_path)
    assert not dest.exists() and not (tmp_path / "eval" / "results" / "figures").exists()
    assert not dest.with_suffix(".md").exists()
    with pytest.raises(SystemExit):
        adopt.main([str(src), str(dest), "--note", "no equals sign"])
    assert "KEY=TEXT" in capsys.readouterr().err


def test_figure_suffix_keeps_a_second_run_beside_the_first(tmp_path):
    src, back, _ = returned(tmp_path)
    figs = tmp_path / "eval" / "results" / "figures"
    first = tmp_path / "eval" / "results" / "t.json"
    adopt.adopt(src, first, None, back, {}, tmp_path)
    (back / "push_t_table_a.png").write_bytes(b"png-a2")
    second = tmp_path / "eval" / "results" / "t_run2.json"
    names = adopt.adopt(src, second, None, back, {}, tmp_path, figure_suffix="_run2")
    assert names == ["push_t_table_a.png", "push_t_table_b.png"]
    got = json.loads(second.read_text())
    assert got["figures"] == ["eval/results/figures/push_t_table_a_run2.png",
                              "eval/results/figures/push_t_table_b_run2.png"]  # fmt: skip
    assert got["rows"][0]["figure"] == "eval/results/figures/push_t_table_a_run2.png"
    assert (figs / "push_t_table_a_run2.png").read_bytes() == b"png-a2"
    assert (figs / "push_t_table_a.png").read_bytes() == b"png-a"  # the first run's, untouched
    assert json.loads(first.read_text())["rows"][0]["figure"].endswith("/push_t_table_a.png")
    with pytest.raises(SystemExit, match="figure-suffix"):
        adopt.adopt(src, second, None, back, {}, tmp_path, figure_suffix="/x")
