"""benchmarks/soak.py's verdict on the replan rate: scene by scene, so a run that ends on slower
scenes is not called a drop and a real slowdown on the same scenes is."""

from __future__ import annotations

import soak


def _trials(rates_by_pass: list[dict[int, float]], trial_s: float = 20.0) -> list[dict]:
    trials, t = [], 0.0
    for rates in rates_by_pass:
        for seed, rate in rates.items():
            trials.append({"seed": seed, "t": t, "outcome": "timeout", "replan_rate": rate})
            t += trial_s
    return trials


def test_the_same_scenes_at_the_same_rate_are_no_drop_whatever_the_order():
    scene_rates = {0: 8.0, 1: 4.0, 2: 6.0}
    passes = [scene_rates, dict(reversed(list(scene_rates.items()))), scene_rates]
    change = soak.same_scene_change(_trials(passes), t_warm=0.0)
    assert change["scenes"] == 3
    assert abs(change["change"]) < 1e-9


def test_a_slowdown_on_the_same_scenes_is_a_drop():
    early = {0: 8.0, 1: 4.0, 2: 6.0}
    late = {s: 0.8 * r for s, r in early.items()}
    change = soak.same_scene_change(_trials([early, early, late]), t_warm=0.0)
    assert abs(change["change"] + 0.2) < 1e-9
    summary = soak.summarise([], _trials([early, late]), 0.0, 60.0, [])
    assert not summary["replan_ok"]


def test_trials_before_the_warm_up_and_without_a_rate_do_not_count():
    trials = _trials([{0: 1.0, 1: 1.0}, {0: 5.0, 1: 5.0}, {0: 5.0, 1: None}])
    change = soak.same_scene_change(trials, t_warm=40.0)  # the first pass is warm-up
    assert change["scenes"] == 1 and abs(change["change"]) < 1e-9
    assert soak.same_scene_change(trials[:2], t_warm=0.0)["change"] is None
