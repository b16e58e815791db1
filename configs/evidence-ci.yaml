# CI size of configs/evidence.yaml (given after it): three 30-frame sequences (three
# leave-one-sequence-out folds), one epoch, two seeds per fold, a small input; the same world
# seed, repeats, backends, baselines and figures.
#   snakemake --configfile configs/evidence.yaml configs/evidence-ci.yaml --cores 2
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
