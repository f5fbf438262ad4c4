# @package _global_
# The default of `python src/train.py`: the synthetic scene, a small ensemble at reduced resolution, a few epochs.
# Proves that every stage runs (generation, preparation, training, evaluation) in about 20 minutes on 2 CPU cores.
defaults:
  - override /scene: synthetic
  - override /ensemble: 30x2
  - override /trainer: cpu
scene:
  image_downsample: 2        # 640x360 -> 320x160
trainer:
  max_epochs: 3
data:
  patch_size: 64
  batch_size: 4
  num_workers: 1
  val_max_images: 20
