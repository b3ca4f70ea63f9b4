"""PREFORL: preference-based policy optimisation from sparse-reward offline datasets.

The library has no Ray and no MLflow imports: trackers plug in through
``preforl.logger.Logger`` and evaluation executors through ``preforl.evaluate.Executor``.
"""

__all__: list[str] = []  # no names of its own: each module lists its public names in __all__
