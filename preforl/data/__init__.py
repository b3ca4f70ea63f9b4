"""Offline datasets: trajectories, Minari storage and the generated suites."""
