labels:
  classes: 5
  split: {kind: sequence, val_sequences: ["03"]}
