"""Holm's step-down adjustment: decisions that hold for a whole family of rows at once.

Read side by side, a hundred verdicts each at 5% make about five wrong decisions where nothing
is there. Holm (1979) controls the chance of any wrong decision in the family at 5% without
assuming the tests independent: sort the m p-values, p(1) <= ... <= p(m); the adjusted
p(i) is max over j <= i of min(1, (m - j + 1) p(j)); a row keeps its decision when its
adjusted p-value is below 5%, and is inconclusive otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["holm"]


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-adjusted p-values, in the order given."""
    p = np.asarray(p_values, dtype=float)
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted.tolist()
