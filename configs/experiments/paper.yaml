# The paper's Experiments 1-3 grid on KITTI: every freezing configuration with both
# classification losses, plus the MSE regression, each on the random 80/20 split and on a
# sequence-held-out split (which shows how much the random split leaks).
# Learning rates (the paper's): 1e-3 new/modified layers, 1e-4 pretrained classifier,
# 1e-5 last conv layer: set in configs/kitti.yaml train.lrs.
# 4 x 2 + 1 = 9 configurations x 2 splits = 18 array tasks.
# `slamperf figures` picks runs by their freeze/loss tags, not by experiment group (see
# slamperf/tracking/figures.py): Figure 2 = new-only/CE, Figures 3-4 = every freezing
# configuration with CE, Figures 5-6 = +conv5 with EMD² and with CE, on the study's split
# (labels.split.kind). The freezing configurations are split into three hypotheses only so
# that each point's experiment_group tag says which experiment it first serves, and the
# workflow asks for every figure (slamperf.grid.workflow.figures_for reads those tags).
product:
  labels.split:
    - {kind: random, val_fraction: 0.2, seed: 0}
    - {kind: sequence, val_sequences: ["08", "09", "10"]}
hypotheses:
  - name: frozen
    product:
      train.freeze.schedule: [new-only]
      train.loss.kind: [ce, emd2]
    tags: {experiment_group: exp1}
  - name: freezing
    product:
      train.freeze.schedule: [+fc-last, +fc-all]
      train.loss.kind: [ce, emd2]
    tags: {experiment_group: exp2}
  - name: final
    product:
      train.freeze.schedule: [+conv5]
      train.loss.kind: [ce, emd2]
    tags: {experiment_group: exp3}
  - name: regression
    set:
      train.freeze.schedule: +conv5
      train.loss.kind: mse
      train.model.formulation: regression
