# The evidence study (issue 14): the stereo CNN against the majority, class-prior and
# hand-engineered-feature baselines on every fold of a leave-one-sequence-out split, three
# training seeds per fold, beside the label-noise ceiling of three ORB-SLAM3 repeats; and
# the ceilings of KISS-ICP's and ORB-SLAM2's (the paper's system, in its image) three
# repeats beside it, for the labels of other SLAM systems.
#   snakemake --configfile configs/evidence.yaml --cores 2      (or --profile slurm)
#   CI size: snakemake --configfile configs/evidence.yaml configs/evidence-ci.yaml
# Fixed before any training and never changed after looking at results: the world seed
# (study.seed 1219: synth draws the six worlds of sequences 00..05 from it; the SLAM repeats
# use seeds 1219..1221), the sequences, the folds, the training seeds 0..2.
# Plans (tests/test_workflow.py::test_evidence_study_plans): 54 SLAM runs (6 sequences x 3
# backends x 3 repeats), 3 label-noise reports, 18 trainings. ORB-SLAM2 runs in podman
# (localhost/slamperf-orbslam2:latest, `make images`); the other two natively.
study:
  name: evidence
  seed: 1219
data:
  sequences: ["00", "01", "02", "03", "04", "05"]
  synth: {frames: 200}
slam:
  # the first backend's labels train the grid; kiss-icp's and orbslam2's are built (and
  # their noise) beside
  backends: [orbslam3, kiss-icp, orbslam2]
  runtime: {orbslam3: native, kiss-icp: native, orbslam2: podman}
  timeout_s: 900
  # container limits (orbslam2's only): 2 CPUs, 8g, the defaults
  # ORB-SLAM2 loses track for good in a hard stretch (it starts no new map once its map has
  # > 5 keyframes; docker/README.md): keep such runs, their lost frames get no label, as
  # configs/demo-paper-systems.yaml does; the native systems keep the default 0.5
  min_coverage: {orbslam3: 0.5, kiss-icp: 0.5, orbslam2: 0.1}
  repeats: 3
labels:
  delta: 1
  classes: 5
  # labels from the first repeat (the paper's way); noise.json holds the ceiling
  aggregate: first
  split: {kind: loso}
train:
  # The recipe (Adam 1e-4 for every layer, cosine, 64x208) is the one that learned on an
  # independent world (benchmarks/_trained_model.py: synth seed 0, 4 x 240 frames, 12 epochs,
  # held-out kappa 0.27 / 0.34), not chosen on this study's sequences. Epochs are set by the
  # 90-minute budget: an epoch of ~1,000 frames takes ~40 s with two trainings side by side
  # here, so 12 epochs would take ~115 min for the study; 8 fit. History, stated because the
  # results were seen: a 6-epoch draft was stopped after 2 epochs for time (val QWK 0.000
  # then), and a 12-epoch run was stopped after 5 epochs of its first two trainings for time
  # (val t QWK 0.16 and 0.03 then). The worlds, folds and seeds never changed.
  epochs: 8
  batch_size: 32
  device: cpu
  workers: 0
  threads: 1
  baselines: true
  model: {arch: alexnet, pretrained: false, input_size: [64, 208]}
  freeze: {schedule: all}
  optimizer: {name: adam, weight_decay: 0.0}
  lrs: {new: 1.0e-4, classifier: 1.0e-4, conv5: 1.0e-4, conv: 1.0e-4}
  scheduler: {name: cosine}
  augment: {brightness: 0.1, contrast: 0.1}
grid:
  executor: jobs
  hypotheses:
    - name: final
      product:
        train.fold: [0, 1, 2, 3, 4, 5]
        train.seed: [0, 1, 2]
      tags: {experiment_group: evidence}
# the evidence figure and table (slamperf.tracking.evidence), not the paper's Figures 2-6:
# the 18 runs share one freezing schedule and loss
figures: {kind: evidence}
resources:
  default: {mem_mb: 1500, runtime: 30, cpus_per_task: 1}
  train: {mem_mb: 3000, runtime: 60, cpus_per_task: 1}
