"""The paper's per-trial failure metrics, from timelines of true and estimated poses (ROS-free).

    M_pos: mean over estimator frames of (1/N) sum_i ||true - estimated position|| of the N
           container objects (m); how far the models' world is from the real one.
    M_rot: mean over frames of the angle between the true and the modelled orientation of the
           held object (rad); the modelled one assumes it is rigidly on the pump tip.
    M_per: mean over frames of the number of container objects whose estimate is a physics
           prediction (the mocap did not see them).

Each estimate frame is paired with the latest ground-truth frame at or before its time.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from packitin_mpc.goal import Outcome

# packitin_msgs/TaskStatus.OUTCOME_* -> name, as the MPC's goal life cycle names them
OUTCOMES = {int(outcome): outcome.label for outcome in Outcome}


def quaternion_angle(a, b) -> float:
    """The rotation angle (rad) between two unit quaternions (w, x, y, z)."""
    dot = abs(float(np.dot(np.asarray(a, float), np.asarray(b, float))))
    return 2.0 * math.acos(min(1.0, dot))


@dataclass
class FailureMetrics:
    held: str
    objects: list[str]
    _truth_times: list[float] = field(default_factory=list)
    _truth: list[dict] = field(default_factory=list)
    _frames: list[tuple[float, dict, int]] = field(default_factory=list)

    def add_truth(self, t: float, poses: dict) -> None:
        """poses: name -> (pos, quat) of the real world at sim time t (in time order)."""
        if self._truth_times and t < self._truth_times[-1]:
            return  # out of order: the latest truth wins
        self._truth_times.append(t)
        self._truth.append(poses)

    def add_estimate(self, t: float, poses: dict, predicted: set[str]) -> None:
        """poses: name -> (pos, quat) the models used at t; predicted: names not seen."""
        self._frames.append((t, poses, sum(name in predicted for name in self.objects)))

    def summary(self, start: float = -math.inf, end: float = math.inf) -> dict:
        """The three metrics over the estimate frames with start <= t <= end."""
        pos_errors, rot_errors, predicted = [], [], []
        for t, poses, n_predicted in self._frames:
            if not start <= t <= end:
                continue
            i = bisect.bisect_right(self._truth_times, t) - 1
            if i < 0:
                continue
            truth = self._truth[i]
            errors = [float(np.linalg.norm(np.asarray(truth[n][0]) - np.asarray(poses[n][0])))
                      for n in self.objects if n in truth and n in poses]
            if errors:
                pos_errors.append(sum(errors) / len(errors))
            if self.held in truth and self.held in poses:
                rot_errors.append(quaternion_angle(truth[self.held][1], poses[self.held][1]))
            predicted.append(n_predicted)
        mean = lambda values: float(np.mean(values)) if values else None  # noqa: E731
        return {"m_pos": mean(pos_errors), "m_rot": mean(rot_errors), "m_per": mean(predicted),
                "frames": len(predicted)}


def mean_std(values) -> dict:
    values = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not values:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)}
