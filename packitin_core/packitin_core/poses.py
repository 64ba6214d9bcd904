"""The one rule for a measured or received pose: 3 finite numbers, a unit quaternion. ROS-free."""

from __future__ import annotations

import numpy as np

# | |q| - 1 | beyond which a measured orientation is not a rotation.
QUATERNION_TOLERANCE = 0.05


class PoseError(ValueError):
    """A pose that must not be used; `reason` is a short key for rate-limiting."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def check_pose(name: str, pos, quat,
               tolerance: float = QUATERNION_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """(pos, unit quat w, x, y, z) of a pose; PoseError when it is missing, the wrong size,
    NaN/inf, its quaternion zero or its norm off by more than tolerance (math.inf: any non-zero
    quaternion is normalised). The estimator, the bridge's mocap input, the MPC's object states
    and the scene messages share it."""
    if pos is None or quat is None:
        raise PoseError("bad_pose", f"{name}: a valid measurement needs a pose")
    pos = np.asarray(pos, dtype=float).reshape(-1)
    quat = np.asarray(quat, dtype=float).reshape(-1)
    if pos.shape != (3,) or quat.shape != (4,):
        raise PoseError("bad_pose", f"{name}: pose needs 3 + 4 numbers")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
        raise PoseError("pose_nan", f"{name}: pose contains NaN or inf "
                        f"({pos.tolist()}, {quat.tolist()})")
    norm = float(np.linalg.norm(quat))
    if norm < 1e-9 or abs(norm - 1.0) > tolerance:
        raise PoseError("quaternion_norm", f"{name}: quaternion norm {norm:.4f} is not 1 "
                        f"(tolerance {tolerance})")
    return pos.copy(), quat / norm

