train:
  epochs: 12
  batch_size: 32
  device: cpu
  threads: 1
  workers: 0
  seed: 0
  model: {arch: alexnet, pretrained: false, input_size: [64, 208]}
  freeze: {schedule: all}
  optimizer: {name: sgd, momentum: 0.9, weight_decay: 0.0005}
  lrs: {new: 1.0e-2, classifier: 1.0e-2, conv5: 1.0e-2, conv: 1.0e-2}
  augment: {brightness: 0.1, contrast: 0.1}
  scheduler: {name: cosine}
