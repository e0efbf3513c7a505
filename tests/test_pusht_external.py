"""eval/pusht_external.py's episode loop (no gym-pusht needed): the run is written after every
episode, --merge runs only the missing episodes, and --time-limit starts none that the
episodes timed so far say cannot end in time."""

from __future__ import annotations

import pytest

from scripts import load_script

pe = load_script("pusht_external", "eval/pusht_external.py")


class Clock:
    """A clock that each episode advances by its wall time."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def runner(clock, walls):
    ran = []

    def run(idx):
        (i,) = idx
        clock.t += walls[i]
        ran.append(i)
        return [dict(seed=1000 + i, success=False, wall_s=walls[i])]

    return run, ran


def test_episodes_are_written_one_by_one_and_marked_first_in_process():
    clock, writes = Clock(), []
    records = []
    run, ran = runner(clock, {i: (30.0 if i == 0 else 10.0) for i in range(4)})
    n = pe.run_episodes(4, records, run, lambda: writes.append(len(records)), None, 0.0, clock)
    assert n == 4 and ran == [0, 1, 2, 3] and writes == [1, 2, 3, 4]
    assert [r["episode"] for r in records] == [0, 1, 2, 3]
    assert [r["first_in_process"] for r in records] == [True, False, False, False]


def test_merge_runs_only_the_missing_episodes_in_order():
    clock = Clock()
    records = [dict(episode=i, wall_s=10.0, first_in_process=i == 0) for i in (0, 2)]
    run, ran = runner(clock, {i: 5.0 for i in range(5)})
    assert pe.run_episodes(5, records, run, lambda: None, None, 0.0, clock) == 3
    assert ran == [1, 3, 4] and [r["episode"] for r in records] == [0, 1, 2, 3, 4]
    assert records[1]["first_in_process"] and not records[3]["first_in_process"]


def test_time_limit_stops_before_an_episode_that_cannot_end():
    clock = Clock()
    walls = {0: 40.0, 1: 10.0, 2: 10.0, 3: 10.0, 4: 10.0}  # the first of a process compiles
    records = []
    run, ran = runner(clock, walls)
    # episode 0 has no estimate and runs (to 40 s); episode 1 goes by episode 0 alone (42 s
    # needed, 35 left of 75): it does not start
    assert pe.run_episodes(5, records, run, lambda: None, 75.0, 0.0, clock) == 1
    # with a limit of 82: episode 1 (42 s needed, 42 left) runs to 50 s; then the estimate is
    # the later episodes' 10 s + 5%: episodes 2-4 run to 80 s, and episode 5 (2 s left) not
    walls[5] = 10.0
    clock.t, records = 0.0, []
    run, ran = runner(clock, walls)
    assert pe.run_episodes(6, records, run, lambda: None, 82.0, 0.0, clock) == 5
    assert ran == [0, 1, 2, 3, 4] and clock.t == 80.0
    # a new process goes by the slowest first episode on record (40 s + 5% = 42 s)
    clock2 = Clock()
    run2, ran2 = runner(clock2, walls)
    assert pe.run_episodes(6, records, run2, lambda: None, 41.0, 0.0, clock2) == 0
    assert ran2 == [] and len(records) == 5
    # with time enough it runs the missing one, its first (and compiling) episode
    walls[5] = 40.0
    assert pe.run_episodes(6, records, run2, lambda: None, 60.0, 0.0, clock2) == 1
    assert ran2 == [5] and records[-1]["first_in_process"]


def test_episode_time_short_says_why():
    recs = [dict(episode=0, wall_s=40.0, first_in_process=True),
            dict(episode=1, wall_s=10.0, first_in_process=False)]
    assert pe.episode_time_short(None, recs, 0, 1e9, 0.0) is None  # no limit
    assert pe.episode_time_short(100.0, [], 0, 0.0, 0.0) is None  # nothing timed yet
    why = pe.episode_time_short(50.0, recs, 0, 10.0, 0.0)  # a new process: 42 s, 40 left
    assert why.startswith("it needs about 42 s (the slowest call with a compile")
    assert why.endswith("40 s are left of --time-limit 50")
    assert pe.episode_time_short(50.0, recs, 0, 8.0, 0.0) is None
    assert pe.episode_time_short(50.0, recs, 2, 39.0, 0.0) is None  # 10.5 s of 11 left
    why = pe.episode_time_short(50.0, recs, 2, 40.0, 0.0)
    assert why.startswith("it needs about 10 s (the slowest call on record")
    # only this process's first has run: the later episode on record (10 s) is the estimate
    assert pe.episode_time_short(50.0, recs[:1], 1, 0.0, 0.0) is None  # alone: 42 of 50
    assert pe.episode_time_short(50.0, recs[:1], 1, 9.0, 0.0) is not None


def test_batches_run_the_missing_episodes_and_are_timed_as_a_whole():
    """``--batch``: the missing episodes in calls of ``batch`` (the last one short), the first
    call's records all ``first_in_process``, and the next call estimated by the slowest
    call's ``batch_wall_s`` (not by an episode's share of it)."""
    clock, calls = Clock(), []

    def run(idx):
        wall = 60.0 if not calls else 20.0  # the first call compiles
        calls.append(list(idx))
        clock.t += wall
        return [dict(wall_s=wall / len(idx), batch_wall_s=wall) for _ in idx]

    records = [dict(episode=1, wall_s=5.0, first_in_process=True)]
    assert pe.run_episodes(6, records, run, lambda: None, None, 0.0, clock, batch=2) == 5
    assert calls == [[0, 2], [3, 4], [5]]
    assert [r["episode"] for r in records] == [0, 1, 2, 3, 4, 5]
    assert [r["first_in_process"] for r in records] == [True, True, True, False, False, False]
    # a new process: the first call on record took 60 s, so 63 are needed
    calls.clear()
    clock.t = 0.0
    records = [r for r in records if r["episode"] < 4]
    assert pe.run_episodes(6, records, run, lambda: None, 62.0, 0.0, clock, batch=2) == 0
    assert pe.run_episodes(6, records, run, lambda: None, 90.0, 0.0, clock, batch=2) == 2
    assert calls == [[4, 5]]
    # after its first call, a process goes by its later calls (20 s a batch, +5%)
    recs = [dict(episode=i, wall_s=10.0, batch_wall_s=20.0, first_in_process=i < 2)
            for i in range(4)]  # fmt: skip
    assert pe.episode_time_short(100.0, recs, 4, 79.0, 0.0) is None  # 21 of 21 left
    assert "about 21 s" in pe.episode_time_short(100.0, recs, 4, 80.0, 0.0)


@pytest.mark.parametrize("x, stored", [(0.0, 0.0), (None, None), (float("-inf"), "-inf")])
def test_infinite_plan_return_bounds_are_stored_as_text(x, stored):
    assert pe.json_number(x) == stored
