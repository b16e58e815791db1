# CI size of configs/evidence.yaml (given after it), run end to end by the test suite
# (tests/test_evidence_study.py): two 30-frame sequences (two leave-one-sequence-out folds),
# the two native backends (ORB-SLAM3's labels train; KISS-ICP's ceiling joins the table as a
# label set no point trains on), two repeats (one label-noise pair), one seed per fold, one
# epoch, a 64x64 input; the same world seed, labels, model, recipe, baselines and figures.
#   snakemake --configfile configs/evidence.yaml configs/evidence-ci.yaml --cores 2
# The backends are named here so that evidence.yaml's ORB-SLAM2 (podman) stays out of this
# test's time (its image and runs have tests of their own); 64x64 is about the smallest
# input AlexNet's three max-pools leave a feature map for (63; 32 fails). The batch (32) is
# evidence.yaml's: one step per epoch.
# Measured (2026-12-20, the shared 2-core AMD EPYC VM, the test at nice 19 beside other work;
# no quiet window yet): 30 jobs, the test 5 min 42 s at load 5.2-9.2. Per job (wall / CPU
# from the benchmark TSVs): training 58 / 17 s, evaluation 42 / 6 s, a SLAM run 8-19 / 3 s,
# label 17 / 5 s, label noise 13-32 / 2-5 s, synth 39 / 4 s, mlflow init 33 / 4 s, grid
# launch 25 / 3 s, figures 16 / 7 s, summary 7 / 5 s; ~120 s of CPU over all jobs, about
# 65 s of it on the critical path, so ~1.5-2 min quiet (an estimate). Nearly all of it is
# process start-up (importing torch, MLflow) and, in training, saving and logging AlexNet's
# 57 M parameters (its 4096-wide classifier, whatever the input size). Under nice-0 work an
# ORB-SLAM3-only draft took 20 min 34 s (figures and summary got 1.5-3 % of a core).
data:
  sequences: ["00", "01"]
  synth: {frames: 30}
slam:
  backends: [orbslam3, kiss-icp]
  repeats: 2
train:
  epochs: 1
  model: {input_size: [64, 64]}
grid:
  hypotheses:
    - name: final
      product:
        train.fold: [0, 1]
        train.seed: [0]
      tags: {experiment_group: evidence}
