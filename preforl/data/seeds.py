"""Episode seed ranges shared by every suite.

Seeds come in blocks of ``SEED_BLOCK``: block ``b`` of a range starting at ``base`` is
``base + b*SEED_BLOCK + i``. Evaluation seeds start at ``EVAL_SEED_BASE``, above every data
seed, so evaluation never replays a demonstration's start and run seeds never share episodes.
"""

from __future__ import annotations

__all__ = ["EVAL_SEED_BASE", "SEED_BLOCK", "eval_seeds", "seed_block"]

EVAL_SEED_BASE = 1_000_000
SEED_BLOCK = 10_000


def seed_block(base: int, block: int, n: int, limit: int | None = None) -> list[int]:
    """``n`` seeds of block ``block`` in the range starting at ``base`` (ending before ``limit``)."""
    if n < 0 or n > SEED_BLOCK or block < 0:
        raise ValueError(f"need 0 <= n <= {SEED_BLOCK} and a seed >= 0, got n={n}, seed={block}")
    start = base + block * SEED_BLOCK
    if limit is not None and start + n > limit:
        raise ValueError(f"seed {block} is past the seed range that ends at {limit}")
    return list(range(start, start + n))


def eval_seeds(n: int, seed: int = 0) -> list[int]:
    """Reset seeds of ``n`` evaluation episodes for run seed ``seed``."""
    return seed_block(EVAL_SEED_BASE, seed, n)
