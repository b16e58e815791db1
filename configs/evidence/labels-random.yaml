labels:
  classes: 5
  split: {kind: random, val_fraction: 0.2, seed: 0}
