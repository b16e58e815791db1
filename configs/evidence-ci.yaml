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
# Measured (2026-12-20, the shared 2-core AMD EPYC VM, the test at nice 19): 30 jobs, the
# test 1 min 49 s quiet (load 0.9-2.7), 5 min 42 s beside other work (load 5.2-9.2). Per job
# quiet (wall s, from the benchmark TSVs): training 25, evaluation 19-21, synth 7, label
# noise 6-7, a SLAM run 6 (ORB-SLAM3) / 3 (KISS-ICP), mlflow init 5, grid launch 6, grid
# submit 5, label 4-5, vocabulary 5, figures 6, summary 4.5. Nearly all of it is process
# start-up (importing torch, MLflow) and, in training, saving and logging AlexNet's 57 M
# parameters (its 4096-wide classifier, whatever the input size). Under nice-0 work an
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
