"""The packing task's stages, as in the paper's "Task Stages".

PRE_PACK: reach the pack pose lifted by a clearance dz (G empty).
INSERT: go for the pack pose with the obstacle repulsion of G; done when the held object
        reaches the container base (its height within base_tolerance of the pack pose's).
FINE_TUNE: refine towards the pack pose until within fine_tune_tolerance (3D); then DONE.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from packitin_mpc.costs import TaskTarget

PRE_PACK, INSERT, FINE_TUNE, DONE = "PRE_PACK", "INSERT", "FINE_TUNE", "DONE"


@dataclass(frozen=True)
class StageThresholds:
    clearance: float = 0.12             # m, dz of the pre-pack pose above the pack pose
    pre_pack_tolerance: float = 0.03    # m, 3D distance to the pre-pack pose to go on
    base_tolerance: float = 0.015       # m, height above the pack pose that counts as the base
    fine_tune_tolerance: float = 0.015  # m, 3D distance to the pack pose that completes


class PackingTask:
    """Stage logic for one packing goal; `update` moves it on, `target` feeds the cost."""

    def __init__(self, pack_position: np.ndarray, repulsed: tuple[int, ...],
                 thresholds: StageThresholds = StageThresholds(), inside=None):
        """inside(p) -> bool: whether a held-object position is over the container's floor;
        reaching the pack height anywhere else is not reaching the base."""
        self.inside = inside or (lambda p: True)
        self.pack_position = np.asarray(pack_position, float)
        self.repulsed = tuple(repulsed)
        self.thresholds = thresholds
        self.stage = PRE_PACK
        self.insert_steps = 0  # MPC model steps spent in INSERT (drives the OR decay)

    @property
    def pre_pack_position(self) -> np.ndarray:
        return self.pack_position + np.array([0.0, 0.0, self.thresholds.clearance])

    def distance(self, held_position: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(held_position) - self.pack_position))

    def update(self, held_position: np.ndarray, elapsed_steps: int = 0) -> str:
        """Advance the stage from the held object's position; returns the stage."""
        p = np.asarray(held_position, float)
        th = self.thresholds
        if self.stage == PRE_PACK and np.linalg.norm(p - self.pre_pack_position) \
                < th.pre_pack_tolerance:
            self.stage = INSERT
        elif self.stage == INSERT:
            self.insert_steps += max(0, int(elapsed_steps))
            if p[2] - self.pack_position[2] < th.base_tolerance and self.inside(p):
                self.stage = FINE_TUNE
        if self.stage == FINE_TUNE and self.distance(p) < th.fine_tune_tolerance:
            self.stage = DONE
        return self.stage

    def target(self) -> TaskTarget:
        if self.stage == PRE_PACK:
            return TaskTarget(PRE_PACK, self.pre_pack_position)
        if self.stage == INSERT:
            return TaskTarget(INSERT, self.pack_position, self.repulsed, self.insert_steps)
        return TaskTarget(FINE_TUNE, self.pack_position)
