# The demo with the paper's own SLAM systems: ORB-SLAM2 (stereo) and A-LOAM, each in the
# image `make images` builds from its pinned sources (docker/README.md), on the same
# synthetic world, through labels, training, evaluation and figures. Needs podman:
#   make images && snakemake --cores 2 --configfile configs/demo-paper-systems.yaml
# (`make demo` stays on the native ORB-SLAM3 and KISS-ICP, which need no images.)
study:
  name: demo-paper
  seed: 0
data:
  sequences: ["00", "01", "02"]
  # 400 frames: room for a lidar corridor (150 m into the drive, walls 60 m beyond it)
  # and 8-10 camera conditions per sequence; synth's demo preset default is the same.
  synth: {frames: 400}
slam:
  backends: [orbslam2, loam]
  runtime: podman  # images: each backend's default (localhost/slamperf-orbslam2, -loam)
  timeout_s: 1800  # A-LOAM in lock step: ~3 scans/s here (docker/README.md)
  cpus: 2
  memory: 4g
  # ORB-SLAM2 loses track for good in a hard stretch of 00 and 02 (it starts no new map
  # once its map has > 5 keyframes; docker/README.md): keep those runs, their lost frames
  # get no label, as the paper's own lost frames did
  min_coverage: 0.1
labels:
  delta: 1
  classes: 5
  # sequence 02 held out: a random frame split would leak near-duplicate neighbours into
  # validation (the label sidecar's leakage report), flattering every model
  split: {kind: sequence, val_sequences: ["02"]}
train:
  # 8 epochs of the ~680 frames of sequences 00-01: loss curves, and a CNN that passes the
  # majority and prior baselines, inside the demo's 20 minutes on 2 cores (README)
  epochs: 8
  batch_size: 32
  device: cpu
  workers: 0
  # the two grid points train side by side, one core each (resources.train below)
  threads: 1
  model: {arch: alexnet, pretrained: false, input_size: [64, 208]}
  # No ImageNet weights offline: every layer starts random, so every layer trains (a
  # schedule that freezes some, e.g. the paper's +conv5, would keep them random filters;
  # training warns about it). The paper's per-group learning rates assume pretrained
  # filters; from scratch one rate for all, Adam, as benchmarks/_trained_model.py (SGD 1e-2
  # was still at chance after 4 of 8 epochs here: train.loss 3.207 vs ln 5 x 2 = 3.219).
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
        train.loss.kind: [ce, emd2]
      tags: {experiment_group: exp3}
resources:
  default: {mem_mb: 1500, runtime: 20, cpus_per_task: 1}
  train: {mem_mb: 3000, runtime: 30, cpus_per_task: 1}
