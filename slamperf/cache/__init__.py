"""Cache stage: every stereo pair of a label table decoded and resized once, memory-mapped.

Training input, built between labelling and training: :mod:`.cache` (build / open the
per-sequence arrays and their manifests), :mod:`.dataset` (the Dataset training and
evaluation read them through), :mod:`.cli` (``slamperf cache build``).
"""
