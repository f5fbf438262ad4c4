# @package _global_
# The paper's setup trained with the official 3dv24 recipe in every constant (SLD*, 1000 landmarks as 125 x 8,
# 640x352 input, 200 epochs, float32, [0, 1] input, summed MSE, 4 + 4 patches of 96 px, 8 items a batch, AdamW 1e-3,
# StepLR 40 x 0.5), from the ImageNet EfficientNet-Lite0 the official code starts from (the backbone group's
# default: tf_efficientnet_lite0, pretrained imagenet, the official stride surgery); for GPU users:
#   python src/train.py experiment=indoor6_sldstar scene.name=scene1 paths.data_dir=/path/to/data
# tests/test_ablations.py lists every constant against the official value (docs/official_code.md).
defaults:
  - override /scene: indoor6
  - override /visibility: mesh
  - override /ensemble: 125x8
  - override /trainer: gpu
  - override /loss: mse
scene:
  image_downsample: 2
model:
  normalize_input: none   # the official code feeds the TF weights [0, 1] images
trainer:
  max_epochs: 200
  precision: 32-true      # the official code trains without AMP
data:
  batch_size: 8
  num_workers: 4
  val_max_images: null
