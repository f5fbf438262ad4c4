# @package _global_
# The paper's setup (SLD*, 1000 landmarks as 125 x 8, 640x352 input, 200 epochs), for GPU users:
#   python src/train.py experiment=indoor6_sldstar scene.name=scene1 paths.data_dir=/path/to/data
defaults:
  - override /scene: indoor6
  - override /visibility: mesh
  - override /ensemble: 125x8
  - override /trainer: gpu
scene:
  image_downsample: 2
trainer:
  max_epochs: 200
data:
  batch_size: 8
  num_workers: 4
  val_max_images: null
