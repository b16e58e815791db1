# Issue 16's evidence, smallest honest size: does the lidar model predict a lidar SLAM
# system's per-frame error better than the camera model? Three synthetic sequences of 400
# frames (room for a lidar corridor each), labels of KISS-ICP (native) and of the paper's
# A-LOAM (in its image, localhost/slamperf-loam), sequence 02 held out, stereo vs lidar input
# crossed with the labelling system, 4 epochs.
#   snakemake --configfile configs/evidence-lidar.yaml --cores 2
# Run (docs/benchmarks.md, "Does the right sensor predict its own system better?"): the
# KISS-ICP half alone once, 12 min 57 s wall on the shared 2-core VM at load 4.5-5.7.
study:
  name: evidence-lidar
  seed: 0
data:
  sequences: ["00", "01", "02"]
  synth: {frames: 400}
slam:
  # the first backend's labels train a point; the grid below swaps the order
  backends: [kiss-icp, loam]
  runtime: {kiss-icp: native, loam: podman}
  timeout_s: {kiss-icp: 600, loam: 1800}  # A-LOAM in lock step: ~3 scans/s here
  cpus: 2
  memory: 4g
labels:
  delta: 1
  classes: 5
  split: {kind: sequence, val_sequences: ["02"]}
train:
  epochs: 4
  batch_size: 32
  device: cpu
  workers: 0
  threads: 1
  baselines: true
  model: {arch: alexnet, pretrained: false, input_size: [64, 208], range_image: {rows: 64, cols: 512}}
  freeze: {schedule: all}
  optimizer: {name: adam, weight_decay: 0.0}
  lrs: {new: 1.0e-4, classifier: 1.0e-4, conv5: 1.0e-4, conv: 1.0e-4}
  scheduler: {name: cosine}
  augment: {brightness: 0.0, contrast: 0.0}
grid:
  executor: jobs
  hypotheses:
    - name: final
      product:
        slam.backends: [[kiss-icp, loam], [loam, kiss-icp]]
        train.model.input: [stereo, lidar]
      tags: {experiment_group: lidar-evidence}
figures: {kind: evidence}
resources:
  default: {mem_mb: 1500, runtime: 20, cpus_per_task: 1}
  train: {mem_mb: 3000, runtime: 30, cpus_per_task: 1}
