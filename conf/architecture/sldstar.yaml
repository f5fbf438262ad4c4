# @package _global_
# SLD*: EfficientNet-Lite0, 320 ch at 1/8, no upsampling.
defaults:
  - override /model: sldstar
  - override /backbone: tf_efficientnet_lite0
