# @package _global_
# SLD (ResNet-18, 1/4, upsampling) vs SLD* (EfficientNet-Lite0, 1/8) at equal landmarks, quick CPU variant: one
# network of 60 landmarks (the paper's 300 x 1 scaled down by 5, as in `ablation=ensemble`; the SLD* job is the
# `ablation=capacity` job of the same size).
# Same as: python src/train.py -m ensemble=60x1 architecture=sld,sldstar
defaults:
  - override /ensemble: 60x1
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      architecture: sld,sldstar
