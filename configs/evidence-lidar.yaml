# Issue 16's evidence, smallest honest size: does the lidar model predict KISS-ICP's per-frame
# error better than the camera model? Three synthetic sequences of 400 frames (room for a
# lidar corridor each), KISS-ICP labels, sequence 02 held out, stereo vs lidar input, 4 epochs.
#   snakemake --configfile configs/evidence-lidar.yaml --cores 2
# Run once (docs/benchmarks.md, "Does the right sensor predict its own system better?"):
# 12 min 57 s wall on the shared 2-core VM at load 4.5-5.7.
study:
  name: evidence-lidar
  seed: 0
data:
  sequences: ["00", "01", "02"]
  synth: {frames: 400}
slam:
  backends: [kiss-icp]
  runtime: native
  timeout_s: 600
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
        train.model.input: [stereo, lidar]
      tags: {experiment_group: lidar-evidence}
figures: {kind: evidence}
resources:
  default: {mem_mb: 1500, runtime: 20, cpus_per_task: 1}
  train: {mem_mb: 3000, runtime: 30, cpus_per_task: 1}
