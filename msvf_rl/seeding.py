"""The one check of a seed, shared by the commands' config checks and ``InsertionEnv.set_seed``.

numpy's SeedSequence takes any non-negative int and torch.manual_seed up to 2**64 - 1; the
commands derive further seeds as seed + k, so the bound leaves headroom below torch's. A
negative seed otherwise ended in a numpy traceback ("expected non-negative integer") after
the run directory was made.
"""

from __future__ import annotations

import numbers
from typing import Optional

SEED_BOUND = 2**63


def seed_problem(value) -> Optional[str]:
    """Why ``value`` cannot seed numpy and torch, or None."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 0 <= value < SEED_BOUND:
        return f"seed={value!r} is not valid; it must be an integer in [0, 2**63)"
    return None
