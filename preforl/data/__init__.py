"""Offline datasets: trajectories, Minari storage and the generated suites."""

__all__: list[str] = []  # no names of its own: each module lists its public names in __all__
