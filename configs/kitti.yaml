# The paper on a KITTI odometry download (sequences 00-10 with ground truth):
#   snakemake --configfile configs/kitti.yaml --config kitti_root=/path/to/dataset
# kitti_root holds sequences/XX/{image_0,image_1,velodyne,calib.txt,times.txt} and poses/XX.txt.
kitti_root: /path/to/kitti/dataset
study:
  name: kitti-paper
  seed: 0
data:
  sequences: ["00", "01", "02", "03", "04", "05", "06", "07", "08", "09", "10"]
slam:
  # orbslam2 (stereo) and LOAM (lidar) run in their container images, built ahead of time
  # (docker/); on Alliance clusters use runtime: apptainer with .sif files.
  backends: [orbslam2, loam]
  runtime: podman
  image:
    orbslam2: localhost/slamperf-orbslam2:latest
    loam: localhost/slamperf-loam:latest
  timeout_s: 14400
  cpus: 4
  memory: 16g
labels:
  delta: 1
  classes: 5
  split: {kind: random, val_fraction: 0.2, seed: 0}
train:
  epochs: 30
  batch_size: 32
  device: auto
  workers: 4
  # 128x416, not the 64x208 default: ImageNet filters fine-tuned on a GPU keep a 3x12 conv5
  # map; for the online predictor on a robot's CPU train at the default (README, latency)
  model: {arch: alexnet, pretrained: true, input_size: [128, 416]}
  lrs: {new: 1.0e-3, classifier: 1.0e-4, conv5: 1.0e-5}
grid:
  file: configs/experiments/paper.yaml
  executor: array
  max_parallel: 8
resources:
  attempt_scale: 1.5
  default: {mem_mb: 4000, runtime: 60, cpus_per_task: 1}
  slam: {mem_mb: 16000, runtime: 300, cpus_per_task: 4}
  label: {mem_mb: 8000, runtime: 60, cpus_per_task: 2}
  train: {mem_mb: 32000, runtime: 720, cpus_per_task: 8, gpus: 1}
