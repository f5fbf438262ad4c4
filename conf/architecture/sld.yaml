# @package _global_
# SLD (CVPR 2022) baseline: ResNet-18, 512 ch at 1/4, transposed-conv upsampling.
defaults:
  - override /model: sld
  - override /backbone: resnet18
