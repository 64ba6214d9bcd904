"""The footprint geometry behind the planner's snug candidates."""

from __future__ import annotations

import numpy as np
import pytest

from packitin_core.footprint import footprint_overlaps

SQUARE = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.1], [0.0, 0.1]])  # a 10 cm shadow


@pytest.mark.parametrize("centre, yaw, depth", [
    ((-0.015, 0.05), 0.0, 0.005),         # 5 mm into the square's left side
    ((-0.03, 0.05), 0.0, -0.01),          # 1 cm clear of it
    ((-0.05, 0.05), 0.0, -0.03),          # 3 cm (found by the bounding boxes alone)
    ((-0.025, 0.05), 0.5 * np.pi, 0.005),  # turned: the long side now reaches along x
    ((0.05, 0.05), 0.0, 0.07),            # inside: the way out is along x, 5 + 2 cm
])
def test_the_overlap_is_how_far_the_rectangle_must_move_out(centre, yaw, depth):
    overlaps = footprint_overlaps([SQUARE], np.array([centre]), yaw, 0.02, 0.03)
    assert overlaps.shape == (1, 1)
    assert overlaps[0, 0] == pytest.approx(depth, abs=1e-12)

