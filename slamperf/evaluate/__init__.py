"""Evaluate stage: a finished training run's final model on its held-out split, with baselines.

:mod:`.evaluate` (``evaluation.json`` and the confusion plots; observers are told the result,
the MLflow one logs it into the training's run), :mod:`.cli` (``slamperf evaluate``).
"""
