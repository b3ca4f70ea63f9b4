"""Speed and recall of the state-based degradation neighbour table (preforl.degrade).

Builds a synthetic pool of trajectory states and a set of query states, then times building a
``StateDegrader`` and computing its neighbour table (one ``degrade`` call on all the queries:
k-NN search plus the margin rule) with FAISS IVFFlat against the exact flat index, and reports
the speed-up and the recall@1 of IVF (fraction of queries whose IVF nearest neighbour is the
exact nearest one).

Synthetic data, meant to look like a robot dataset rather than uniform noise: 16 "key
configurations" are drawn from N(0, 2^2 I) in ``dim`` dimensions (a Gaussian mixture). Each
trajectory starts near one of them and ends near another (N(0, 0.3^2) jitter), and moves along
the straight line between the two plus a random walk (step std 0.02 per dimension) and
observation noise (std 0.01). Trajectories are 1000 steps long. Queries are pool states (chosen
uniformly) plus N(0, 0.02^2 I) noise, i.e. nearby states as in a D+ versus D- search. Scores are
uniform in [0, 1) (a dense per-step reward); they affect the margin rule, not the search cost.

Exact search over 1M x 200k states is heavy: ``--exact-queries N`` times the exact table on the
first N queries only and extrapolates linearly to all of them (said so in the output). Recall is
measured on the first ``--recall-queries`` queries.

    python benchmarks/state_degrade.py [--pool 1000000] [--queries 200000] [--dim 39]
        [--nprobe 10] [--nlist N] [--train-size N] [--exact-queries N] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import faiss
import numpy as np

try:
    from preforl.degrade import StateDegrader
except ModuleNotFoundError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from preforl.degrade import StateDegrader

TRAJ_LEN = 1000
N_MODES = 16


def make_data(pool: int, queries: int, dim: int, seed: int = 0):
    """(pool_states, pool_actions, pool_scores, query_states, query_scores), float32."""
    rng = np.random.default_rng(seed)
    modes = rng.normal(0.0, 2.0, size=(N_MODES, dim)).astype(np.float32)
    n_traj = -(-pool // TRAJ_LEN)
    states = np.empty((n_traj, TRAJ_LEN, dim), dtype=np.float32)
    frac = np.linspace(0.0, 1.0, TRAJ_LEN, dtype=np.float32)[:, None]
    for i in range(n_traj):
        start = modes[rng.integers(N_MODES)] + rng.normal(0, 0.3, dim).astype(np.float32)
        end = modes[rng.integers(N_MODES)] + rng.normal(0, 0.3, dim).astype(np.float32)
        walk = np.cumsum(rng.normal(0, 0.02, (TRAJ_LEN, dim)).astype(np.float32), axis=0)
        states[i] = start + (end - start) * frac + walk
    states = states.reshape(-1, dim)[:pool]
    states += rng.normal(0, 0.01, states.shape).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(pool, 8)).astype(np.float32)
    scores = rng.uniform(0, 1, size=pool).astype(np.float32)
    picked = rng.integers(0, pool, size=queries)
    query = states[picked] + rng.normal(0, 0.02, (queries, dim)).astype(np.float32)
    query_scores = rng.uniform(0, 1, size=queries).astype(np.float32)
    return states, actions, scores, query, query_scores


def time_table(pool_data, query, query_scores, **kwargs):
    """(degrader, (actions, found) of every query, build seconds, query seconds)."""
    t0 = time.perf_counter()
    degrader = StateDegrader(*pool_data, **kwargs)
    t1 = time.perf_counter()
    table = degrader.degrade(query, query_scores)
    return degrader, table, t1 - t0, time.perf_counter() - t1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pool", type=int, default=1_000_000)
    parser.add_argument("--queries", type=int, default=200_000)
    parser.add_argument("--dim", type=int, default=39)
    parser.add_argument("--nprobe", type=int, default=10)
    parser.add_argument("--nlist", type=int, default=None, help="default: StateDegrader's auto")
    parser.add_argument("--train-size", type=int, default=None, help="default: 40 * nlist")
    parser.add_argument(
        "--exact-queries",
        type=int,
        default=0,
        help="time exact search on this many queries and extrapolate (0 = all)",
    )
    parser.add_argument("--recall-queries", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="one JSON object on the last line")
    args = parser.parse_args()

    t0 = time.perf_counter()
    *pool_data, query, query_scores = make_data(args.pool, args.queries, args.dim, args.seed)
    print(
        f"data: pool {args.pool} x {args.dim}, {args.queries} queries, "
        f"generated in {time.perf_counter() - t0:.1f} s; faiss threads "
        f"{faiss.omp_get_max_threads()}",
        flush=True,
    )

    ivf, ivf_table, ivf_build, ivf_query = time_table(
        pool_data,
        query,
        query_scores,
        index="ivfflat",
        nprobe=args.nprobe,
        nlist=args.nlist,
        train_size=args.train_size,
        seed=args.seed,
    )
    print(
        f"ivfflat ({ivf.index_type}, nlist {ivf.nlist}, nprobe {ivf.nprobe}, trained on "
        f"{ivf.train_size}): build {ivf_build:.2f} s, query {ivf_query:.2f} s, "
        f"total {ivf_build + ivf_query:.2f} s",
        flush=True,
    )

    n_exact = min(args.exact_queries or args.queries, args.queries)
    exact, exact_table, exact_build, exact_measured = time_table(
        pool_data, query[:n_exact], query_scores[:n_exact], index="flat"
    )
    exact_query = exact_measured * args.queries / n_exact
    extrapolated = n_exact < args.queries
    note = (
        f" (measured {exact_measured:.2f} s on {n_exact} queries, extrapolated linearly)"
        if extrapolated
        else ""
    )
    print(
        f"exact flat: build {exact_build:.2f} s, query {exact_query:.2f} s{note}, "
        f"total {exact_build + exact_query:.2f} s",
        flush=True,
    )

    n_recall = min(args.recall_queries, n_exact)
    exact_top1 = exact.search(query[:n_recall], k=1)[1][:, 0]
    ivf_top1 = ivf.search(query[:n_recall], k=1)[1][:, 0]
    recall = float((exact_top1 == ivf_top1).mean())
    (ivf_actions, ivf_found), (exact_actions, exact_found) = ivf_table, exact_table
    same_found = ivf_found[:n_exact] == exact_found
    same_action = np.all(ivf_actions[:n_exact] == exact_actions, axis=1)
    agreement = float((same_found & same_action).mean())
    found_fraction = float(ivf_found.mean())
    ivf_total, exact_total = ivf_build + ivf_query, exact_build + exact_query
    speedup = exact_total / ivf_total
    print(
        f"speed-up {speedup:.1f}x (total), {exact_query / ivf_query:.1f}x (query only); "
        f"recall@1 {recall:.4f} on {n_recall} queries; table agreement with exact "
        f"{agreement:.4f} on {n_exact} queries; found {found_fraction:.3f}"
    )
    if args.json:
        print(
            json.dumps(
                {
                    "pool": args.pool,
                    "queries": args.queries,
                    "dim": args.dim,
                    "index": ivf.index_type,
                    "nlist": ivf.nlist,
                    "nprobe": ivf.nprobe,
                    "train_size": ivf.train_size,
                    "threads": faiss.omp_get_max_threads(),
                    "ivf_build_s": ivf_build,
                    "ivf_query_s": ivf_query,
                    "ivf_total_s": ivf_total,
                    "exact_build_s": exact_build,
                    "exact_query_s": exact_query,
                    "exact_total_s": exact_total,
                    "exact_queries_measured": n_exact,
                    "exact_extrapolated": extrapolated,
                    "speedup": speedup,
                    "recall_at_1": recall,
                    "recall_queries": n_recall,
                    "table_agreement": agreement,
                    "found_fraction": found_fraction,
                }
            )
        )


if __name__ == "__main__":
    main()
