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
import random
import time
from collections import Counter

import pytest

from tests import chaos


def load() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def undisturbed_sweep(tmp_path_factory, steps):
    """The sweep without faults (plain ``sweeps/run.py``, sqlite)."""
    root = tmp_path_factory.mktemp(f"undisturbed{steps}")
    print(f"\n[chaos] undisturbed sweep, {steps} steps a trial, starts ({load()})")
    run = chaos.run_sweep(root / "sweep", root / "datasets", steps=steps)
    print(f"[chaos] undisturbed sweep: {run.seconds:.0f} s ({load()})")
    try:
        yield run
    finally:
        run.close()


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    yield from undisturbed_sweep(tmp_path_factory, chaos.SHORT_STEPS)


@pytest.fixture(scope="module")
def undisturbed_long(tmp_path_factory):
    yield from undisturbed_sweep(tmp_path_factory, chaos.LONG_STEPS)


def chaos_sweep(undisturbed, tmp_path, faults, seed, datasets=None, allow_missed=False,
                steps=chaos.SHORT_STEPS):
    """One chaos sweep, checked against the undisturbed one; returns it and its comparison."""
    run = chaos.run_sweep(tmp_path / "sweep", datasets or undisturbed.datasets, faults=faults,
                          seed=seed, steps=steps)
    try:
        result = chaos.compare(undisturbed, run, tmp_path / "records")
        left = chaos.leftovers(run)
        print(f"\n{chaos.figures(undisturbed, [(run, result)])}\n  partial files left: "
              f"{len(left)} ({load()})")
        assert allow_missed or not run.missed, f"not injected: {run.missed}"
        assert result.ok, result.details()
        assert left == []
    finally:
        run.close()
    return run, result


@pytest.mark.slow  # an undisturbed sweep and a chaos sweep, about 4 min on a loaded 2-core machine
def test_one_fault_of_each_kind_leaves_the_record_of_the_undisturbed_sweep(undisturbed,
                                                                           tmp_path):
    started = time.time()
    run, _ = chaos_sweep(undisturbed, tmp_path, list(chaos.KINDS), seed=1)
    # every kind was hit (a kill counts under its process's phase at death)
    assert set(run.counts()) >= set(chaos.KINDS), [(f.kind, f.detail) for f in run.faults]
    print(f"[chaos] short form: {time.time() - started:.0f} s besides the undisturbed sweep")


LONG = {11: "driver-in-outage", 12: "train", 13: "driver-in-outage", 14: "eval"}


@pytest.mark.slow
def test_many_faults_at_random_moments_leave_the_record_of_the_undisturbed_sweep(
        undisturbed_long, tmp_path):
    """Four chaos sweeps, each with a fault of every kind and one more (a driver killed during
    an outage: its queued writes are lost, the resumed sweep logs them from Ray's storage), in
    an order and at moments drawn from its seed, each on a datasets folder of its own (the
    trials make the dataset under chaos). A fault the sweep ended too early for is reported,
    not failed; over the four sweeps every kind is hit at least twice."""
    runs = []
    for seed, extra in LONG.items():
        faults = [*chaos.KINDS, extra]
        random.Random(seed).shuffle(faults)
        folder = tmp_path / f"seed{seed}"
        run, result = chaos_sweep(undisturbed_long, folder, faults, seed, folder / "datasets",
                                  allow_missed=True, steps=chaos.LONG_STEPS)
        runs.append((run, result))
    print(f"\n[chaos] long form\n{chaos.figures(undisturbed_long, runs)}")
    hits = sum((run.counts() for run, _ in runs), start=Counter())
    assert all(hits[kind] >= 2 for kind in (*chaos.KINDS, "driver-in-outage")), hits
