"""Chaos sweeps (tests/chaos.py): a 6-trial fp32 sweep on a local Ray, with trial workers
SIGKILLed while they train, evaluate and write checkpoints, the driver SIGKILLed and the sweep
resumed, and the tracking server down for a while, ends with the MLflow record of the same
sweep run undisturbed: one FINISHED run per trial, the same metric points and the same final
checkpoint, bit for bit; and no partial file left where a later run would read it.

The short form (one fault of each kind) runs by default; the long form (several of each, at
moments from other seeds, on a datasets folder the chaos sweeps fill themselves) is ``slow``.
Each prints the chaos figures.
"""

import os
import time

import pytest

from tests import chaos


def load() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    """The sweep without faults (plain ``sweeps/run.py``, sqlite), once per module."""
    root = tmp_path_factory.mktemp("undisturbed")
    print(f"\n[chaos] undisturbed sweep starts ({load()})")
    run = chaos.run_sweep(root / "sweep", root / "datasets")
    print(f"[chaos] undisturbed sweep: {run.seconds:.0f} s ({load()})")
    try:
        yield run
    finally:
        run.close()


def chaos_sweep(undisturbed, tmp_path, faults, seed, datasets=None):
    """One chaos sweep, checked against the undisturbed one; returns it and its comparison."""
    run = chaos.run_sweep(tmp_path / "sweep", datasets or undisturbed.datasets, faults=faults,
                          seed=seed)
    try:
        result = chaos.compare(undisturbed, run, tmp_path / "records")
        left = chaos.leftovers(run)
        print(f"\n{chaos.figures(undisturbed, [(run, result)])}\n  partial files left: "
              f"{len(left)} ({load()})")
        assert not run.missed, f"not injected: {run.missed}"
        assert result.ok, result.details()
        assert left == []
    finally:
        run.close()
    return run, result


def test_one_fault_of_each_kind_leaves_the_record_of_the_undisturbed_sweep(undisturbed,
                                                                           tmp_path):
    started = time.time()
    run, _ = chaos_sweep(undisturbed, tmp_path, list(chaos.KINDS), seed=1)
    # every kind was hit (a kill counts under its process's phase at death)
    assert set(run.counts()) >= set(chaos.KINDS), [(f.kind, f.detail) for f in run.faults]
    print(f"[chaos] short form: {time.time() - started:.0f} s besides the undisturbed sweep")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_many_faults_at_random_moments_leave_the_record_of_the_undisturbed_sweep(
        undisturbed, tmp_path, seed):
    """Two kills of each phase, a driver kill, an outage, and a driver killed during an outage
    (its queued writes lost: the resumed sweep logs them from Ray's storage), in an order drawn
    from the seed, on a datasets folder of its own (the trials make the dataset under chaos)."""
    import random

    faults = ["train", "eval", "checkpoint"] * 2 + ["driver", "tracking", "driver-in-outage"]
    random.Random(seed).shuffle(faults)
    run, _ = chaos_sweep(undisturbed, tmp_path, faults, seed, datasets=tmp_path / "datasets")
    assert all(run.counts()[kind] >= faults.count(kind) for kind in faults), run.counts()
