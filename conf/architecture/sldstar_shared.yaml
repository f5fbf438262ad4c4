# @package _global_
# SLD* with one shared backbone and one head per part (model=sldstar_shared): EfficientNet-Lite0, 320 ch at 1/8.
defaults:
  - override /model: sldstar_shared
  - override /backbone: tf_efficientnet_lite0
