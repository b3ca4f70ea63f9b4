"""gymnasium-robotics' environments (Adroit, AntMaze, PointMaze), registered with Gymnasium.

Importing gymnasium-robotics 1.2.1-1.4.2 prints a notice to stderr that door's, hammer's and
relocate's dense rewards changed in 1.2.1. It concerns Adroit's scores alone, by under half a
normalized point (``preforl/data/adroit.py`` explains and ``tests/test_suite_adroit.py`` checks
it; the README says so beside the suites), and printed by every maze run it stood before the
one line of each of the tool's error messages; so it is kept out of stderr here.
"""

from __future__ import annotations

import contextlib
import io

import gymnasium as gym

with contextlib.redirect_stderr(io.StringIO()):
    import gymnasium_robotics

gym.register_envs(gymnasium_robotics)
