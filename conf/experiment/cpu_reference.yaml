# @package _global_
# The configuration whose accuracy we track on CPU: 640x352 input, 300 landmarks over 2 networks, about an hour
# on 2 cores. Sized for the CPU: smaller patches and batches than the official recipe, and the stride surgery
# variant that keeps the stride-16 stage cheap (same parameters, 35 % fewer multiply-adds).
defaults:
  - override /scene: synthetic
  - override /ensemble: 150x2
  - override /trainer: cpu
scene:
  image_downsample: 1        # 640x360 -> 640x352
backbone:
  stride_mode: surgery_late
trainer:
  max_epochs: 40
  max_time: "00:00:28:00"    # per member
data:
  patch_size: 64
  batch_size: 4
  num_workers: 1
  val_max_images: 16
