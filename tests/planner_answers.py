"""Reading /plan_placement answers in tests."""

from __future__ import annotations

import re

FALLBACK_NOTE = re.compile(r"every descent stayed up: (\d+) snug floor poses")


def uniform_samples(response) -> int:
    """The S samples (uniform and refined) an answer evaluated: samples_evaluated less the
    planner's fallback poses, which its message counts when every descent stayed up."""
    fallback = FALLBACK_NOTE.search(response.message)
    return response.samples_evaluated - (int(fallback.group(1)) if fallback else 0)
