"""One scale for a claim's rows: what 0-100 means when tasks are pooled, and the score's bounds.

Success rates and D4RL normalized scores are on one 0-100 scale already. Maze2D's score is
goals reached per episode, whose scale differs by maze (the paper's PREFORL reaches 2.22 on
umaze and 0.63 on large), so a mean over mazes of raw goals is mostly umaze's. Before pooling,
each maze's goals are normalized to the paper's own PREFORL on that maze (Table 3): 100 = as
many goals per episode as the paper's PREFORL there. The bounds (``SuiteSpec.score_bounds``)
are carried onto the same scale, so "within 2 points of the floor" means 2% of the paper's
PREFORL on a maze.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

from preforl.catalog import get_spec
from tracking.paper import table_cells

__all__ = ["Scale", "scale_of"]

_MAZE2D_TABLE = 3


@dataclass(frozen=True)
class Scale:
    unit: str  # what the pooled 0-100 means
    bounds: tuple[float | None, float | None]  # on that scale
    factors: dict[str, float] = field(default_factory=dict)  # task -> factor (absent: 1)

    def normalize(self, task: str, scores: list[float]) -> list[float]:
        factor = self.factors.get(task, 1.0)
        return [factor * s for s in scores]


@cache
def scale_of(suite: str) -> Scale:
    """The scale of ``suite`` (or of the suite a variant such as ``metaworld-full-demos`` is)."""
    spec = get_spec(suite)
    low, high = spec.score_bounds
    if suite != "maze2d":
        return Scale(spec.score_label, (low, high))
    reference = {c.task: c.mean for c in table_cells(_MAZE2D_TABLE) if c.method == "PREFORL"}
    factors = {task: 100.0 / goals for task, goals in reference.items()}
    shown = ", ".join(f"{task} {goals:g}" for task, goals in reference.items())
    # a floor of 0 goals is 0 on every maze's scale
    return Scale(f"goals per episode as % of the paper's PREFORL on each maze ({shown})",
                 (low, high), factors)
