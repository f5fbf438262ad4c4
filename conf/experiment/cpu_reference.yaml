# @package _global_
# The configuration whose accuracy we track on CPU: 640x352 input, 300 landmarks over 2 networks, ~90 minutes here.
defaults:
  - override /scene: synthetic
  - override /ensemble: 150x2
  - override /trainer: cpu
scene:
  image_downsample: 1        # 640x360 -> 640x352
trainer:
  max_epochs: 12
  max_time: "00:00:30:00"   # per member: the whole run stays within ~75 minutes on 2 cores
data:
  batch_size: 8
  num_workers: 1
  val_max_images: 20
