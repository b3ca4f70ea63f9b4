"""Searches beyond grids (``--search random|optuna``), beside the grid's ``sweeps/space.py``:
``plan`` validates a search before Ray starts (``SearchPlan``, ``GroupSpec``), ``space`` parses
``--space NAME=DIST``, ``searchers`` makes Tune's searcher and scheduler, ``grouped`` is the
trainable that judges one configuration over its tasks and seeds, and ``tuner`` runs it all on
Ray Tune with its MLflow runs."""

__all__: list[str] = []  # no names of its own: each module lists its public names in __all__
