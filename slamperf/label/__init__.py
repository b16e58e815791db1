"""Labels stage: per-frame relative pose error, quantile classes, splits, one dataset table.

Modules: :mod:`.rpe` (vectorised RPE; the SLAM run's ``status.csv`` is read by
:func:`slamperf.slam.contract.read_status`),
:mod:`.segments` (KITTI devkit 100–800 m errors), :mod:`.quantiles` (train-only class edges),
:mod:`.splits` and :mod:`.leakage` (frame/sequence/fold/block splits and their neighbour
leakage), :mod:`.labelset` (split + classes + leakage applied to a table of raw errors),
:mod:`.table` (the dataset table + sidecar), :mod:`.plots`, :mod:`.cli`.
"""
