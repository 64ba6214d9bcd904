"""An insertion path: how the held object goes down to its pack pose, the planner's search to the
MPC's INSERT. ROS-free."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class InsertionPath:
    """The held object's pose along an insertion, from the pre-pack pose down: times (n,) s
    from the INSERT's start, its centre (n, 3) and z axis (n, 3), world frame; and the push
    (n, 3) N, world frame, that the search's drive exerted on the tool there beyond carrying
    it (None: not known)."""

    times: np.ndarray
    positions: np.ndarray
    zaxes: np.ndarray
    forces: np.ndarray | None = None

    def __post_init__(self) -> None:
        times, positions, zaxes = (np.asarray(a, float) for a in
                                   (self.times, self.positions, self.zaxes))
        n = times.shape[0] if times.ndim == 1 else 0
        if n < 2 or positions.shape != (n, 3) or zaxes.shape != (n, 3) or not (
                np.all(np.isfinite(times)) and np.all(np.isfinite(positions))
                and np.all(np.isfinite(zaxes)) and np.all(np.diff(times) > 0.0)):
            raise ValueError("an insertion path needs n >= 2 increasing finite times, (n, 3) "
                             "finite positions and z axes")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "zaxes", zaxes)
        if self.forces is not None:
            forces = np.asarray(self.forces, float)
            if forces.shape != (n, 3) or not np.all(np.isfinite(forces)):
                raise ValueError("an insertion path's forces must be (n, 3) finite numbers")
            object.__setattr__(self, "forces", forces)

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centres (len(t), 3) and z axes' x, y (len(t), 2) at times t, held at the ends."""
        t = np.asarray(t, float)
        positions = np.column_stack([np.interp(t, self.times, self.positions[:, k])
                                     for k in range(3)])
        zaxis_xy = np.column_stack([np.interp(t, self.times, self.zaxes[:, k])
                                    for k in range(2)])
        return positions, zaxis_xy

    def force_at(self, t: np.ndarray) -> np.ndarray:
        """The push (len(t), 3) at times t, held at the ends; zeros when none is known."""
        t = np.asarray(t, float)
        if self.forces is None:
            return np.zeros((len(t), 3))
        return np.column_stack([np.interp(t, self.times, self.forces[:, k]) for k in range(3)])
