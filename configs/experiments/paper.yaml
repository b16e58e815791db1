# The paper's Experiments 2-3 grid on KITTI: every freezing configuration with both
# classification losses, plus the MSE regression, each on the random 80/20 split and on a
# sequence-held-out split (which shows how much the random split leaks).
# Learning rates (the paper's): 1e-3 new/modified layers, 1e-4 pretrained classifier,
# 1e-5 last conv layer: set in configs/kitti.yaml train.lrs.
# 4 x 2 + 1 = 9 configurations x 2 splits = 18 array tasks.
# Tags: the freezing runs are Experiment 2 (Figures 3-4, on the random split); the paper's
# Figure 2 (exp1 frozen baseline) and Figures 5-6 (exp3 final CE vs EMD²) need runs tagged
# exp1/exp3, which in this grid would duplicate freezing points (new-only/CE, +conv5/CE|EMD²).
product:
  labels.split:
    - {kind: random, val_fraction: 0.2, seed: 0}
    - {kind: sequence, val_sequences: ["08", "09", "10"]}
hypotheses:
  - name: freezing
    product:
      train.freeze.schedule: [new-only, +fc-last, +fc-all, +conv5]
      train.loss.kind: [ce, emd2]
    tags: {experiment_group: exp2}
  - name: regression
    set:
      train.freeze.schedule: +conv5
      train.loss.kind: mse
      train.model.formulation: regression
