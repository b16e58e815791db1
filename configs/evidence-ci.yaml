# CI size of configs/evidence.yaml (given after it): three 30-frame sequences (three
# leave-one-sequence-out folds), one epoch, two seeds per fold, a small input; the same world
# seed, repeats, backends, baselines and figures.
#   snakemake --configfile configs/evidence.yaml configs/evidence-ci.yaml --cores 2
# Measured once (2026-12-19, the shared 2-core EPYC at load 14-20 from other work): 46 jobs in
# 24 min 17 s (each training ~2.5-3.7 min and evaluation ~2-2.5 min, mostly start-up and
# logging; a SLAM run ~16-23 s; ORB-SLAM3's 3 repeats: ceiling QWK t 0.870, r 0.914). Too slow
# for the test suite, which plans it (tests/test_workflow.py::test_evidence_study_plans) and
# builds the evidence figures from a store with known metrics (tests/test_evidence.py).
data:
  sequences: ["00", "01", "02"]
  synth: {frames: 30}
train:
  epochs: 1
  batch_size: 8
  model: {input_size: [64, 128]}
grid:
  hypotheses:
    - name: final
      product:
        train.fold: [0, 1, 2]
        train.seed: [0, 1]
      tags: {experiment_group: evidence}
