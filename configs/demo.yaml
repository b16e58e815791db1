# The embedded demo: a small synthetic KITTI-format world, two real SLAM systems, a
# two-point grid, CPU only. `make demo` runs it locally on 2 cores.
study:
  name: demo
  seed: 0
data:
  sequences: ["00", "01", "02"]
  # 400 frames: room for a lidar corridor (150 m into the drive, walls 60 m beyond it)
  # and 8-10 camera conditions per sequence; synth's demo preset default is the same.
  synth: {frames: 400}
slam:
  backends: [orbslam3, kiss-icp]
  runtime: native
  timeout_s: 600
labels:
  delta: 1
  classes: 5
  split: {kind: random, val_fraction: 0.2, seed: 0}
train:
  epochs: 1
  batch_size: 8
  device: cpu
  workers: 0
  threads: 2
  model: {arch: alexnet, pretrained: false, input_size: [64, 208]}
  freeze: {schedule: +conv5}
grid:
  executor: jobs
  hypotheses:
    - name: final
      product:
        train.loss.kind: [ce, emd2]
      tags: {experiment_group: exp3}
resources:
  default: {mem_mb: 1500, runtime: 20, cpus_per_task: 1}
  train: {mem_mb: 3000, runtime: 30, cpus_per_task: 2}
