"""The task's stages beyond the paper: a stalled INSERT lifts back and retries, a bounded
number of times."""

import numpy as np

from packitin_mpc.task import FINE_TUNE, INSERT, PRE_PACK, PackingTask, StageThresholds

PACK = np.array([0.55, 0.0, 0.0625])
DT = 0.006


def _inserting(thresholds=None) -> PackingTask:
    task = PackingTask(PACK, (), thresholds or StageThresholds(), timestep=DT)
    assert task.update(task.pre_pack_position) == INSERT
    return task


def _hold(task, position, seconds) -> list[str]:
    """Stages over `seconds` of MPC cycles of 40 ms at one held position."""
    return [task.update(position, elapsed_steps=7) for _ in range(int(seconds / 0.042))]


def test_an_insert_that_keeps_descending_never_retries():
    task = _inserting()
    z = task.pre_pack_position[2]
    while z > PACK[2] + 0.02:
        z -= 0.001  # 1 mm per 40 ms cycle: 2.5 cm/s
        assert task.update(PACK + [0, 0, z - PACK[2]], elapsed_steps=7) == INSERT
    assert task.retries == 0


def test_a_stalled_insert_lifts_back_and_needs_the_tight_tolerance_to_insert_again():
    task = _inserting()
    th = task.thresholds
    stuck = PACK + [0.0, 0.02, 0.066]  # resting on a neighbour's rim, 2 cm off in y
    stages = _hold(task, stuck, th.stall_time + 0.2)
    assert stages[0] == INSERT and stages[-1] == PRE_PACK and task.retries == 1
    assert _hold(task, stuck, 0.2)[-1] == PRE_PACK, "still low: not back up yet"
    up_but_off = task.pre_pack_position + [0.0, 2 * th.retry_tolerance, 0.0]
    assert task.update(up_but_off) == PRE_PACK, "the first tolerance would do; a retry's not"
    assert task.update(task.pre_pack_position + [0.0, 0.5 * th.retry_tolerance, -0.02]) == INSERT
    assert task.update(PACK + [0.03, 0.0, 0.5 * th.base_tolerance]) == FINE_TUNE


def test_retries_stop_after_max_retries_and_zero_is_the_papers_behaviour():
    th = StageThresholds(max_retries=2)
    task = _inserting(th)
    stuck = PACK + [0.0, 0.0, 0.066]
    for _ in range(3):
        _hold(task, stuck, th.stall_time + 0.1)
        if task.stage == PRE_PACK:
            task.update(task.pre_pack_position)
    assert task.retries == 2 and task.stage == INSERT
    paper = _inserting(StageThresholds(max_retries=0))
    assert set(_hold(paper, stuck, 3 * th.stall_time)) == {INSERT}


def test_a_retry_that_reaches_the_base_on_its_way_counts_as_reaching_it():
    task = _inserting()
    th = task.thresholds
    stuck = PACK + [0.0, 0.01, 0.066]
    _hold(task, stuck, th.stall_time + 0.1)
    assert task.stage == PRE_PACK and task.retries == 1
    assert task.update(PACK + [0.0, 0.02, 0.5 * th.base_tolerance]) == FINE_TUNE
    beside = _inserting()
    _hold(beside, stuck, th.stall_time + 0.1)
    outside = PACK + [2 * th.pre_pack_tolerance, 0.0, 0.5 * th.base_tolerance]
    assert beside.update(outside) == PRE_PACK, "at the height, but not over the pack pose"


def test_a_goal_replacing_a_stalled_one_starts_as_its_retry():
    """A new placement after a stall (retries given): low over the new spot it lifts first,
    needs the retry's tolerance, and its stalls count on towards max_retries."""
    th = StageThresholds(max_retries=2)
    task = PackingTask(PACK, (), th, timestep=DT, retries=1)
    assert task.retries == 1 and task.stalls == 0
    low = PACK + [0.0, 0.0, 0.066]
    assert task.update(low) == PRE_PACK, "a fresh goal would go on to INSERT from here"
    fresh = PackingTask(PACK, (), th, timestep=DT)
    assert fresh.update(low) == INSERT
    assert task.update(task.pre_pack_position + [0.0, 2 * th.retry_tolerance, 0.0]) == PRE_PACK
    assert task.update(task.pre_pack_position) == INSERT
    _hold(task, low, th.stall_time + 0.1)
    assert task.stage == PRE_PACK and task.retries == 2 and task.stalls == 1
    task.update(task.pre_pack_position)
    assert set(_hold(task, low, 2 * th.stall_time)) == {INSERT}, "max_retries reached"
    assert task.stalls == 1


def test_a_retry_that_stops_lining_up_goes_on_within_the_first_tolerance():
    """Up at the pre-pack height but 1.9 cm off, and no closer for stall_time: the retry
    inserts; while it still gets closer, or beyond pre_pack_tolerance, it does not."""
    task = _inserting()
    th = task.thresholds
    _hold(task, PACK + [0.0, 0.0, 0.066], th.stall_time + 0.1)
    assert task.stage == PRE_PACK and task.retries == 1
    off = task.pre_pack_position + [0.0, 0.019, 0.0]
    stages = _hold(task, off, th.stall_time + 0.2)
    assert stages[0] == PRE_PACK and stages[-1] == INSERT
    # one that keeps closing in by more than stall_progress per stall_time waits
    closing = _inserting()
    _hold(closing, PACK + [0.0, 0.0, 0.066], th.stall_time + 0.1)
    for k in range(60):  # 2.5 s, 1 mm closer every 0.2 s
        y = 0.029 - 0.001 * (k // 5)
        assert closing.update(closing.pre_pack_position + [0.0, y, 0.0], 7) == PRE_PACK
    far = _inserting()
    _hold(far, PACK + [0.0, 0.0, 0.066], th.stall_time + 0.1)
    assert set(_hold(far, far.pre_pack_position + [0.0, 1.5 * th.pre_pack_tolerance, 0.0],
                     2 * th.stall_time)) == {PRE_PACK}
