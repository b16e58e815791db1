"""Learning stage: the stereo network, its losses, freezing schedules, training, metrics.

Entry point: :func:`slamperf.train.train.train` (see docs/design.md for the contract with
tracking); CLI ``slamperf train`` and ``slamperf weights``.
"""
