# @package _global_
# The public SLD (branch main: SLD*'s EfficientNet-Lite0 at 4x stride, 8 + 8 patches, raw peak > 0.1, square
# 17-cell window, weights v, 10 RANSAC iterations) vs SLD* at equal landmarks, quick CPU variant: one network of
# 60 landmarks (the paper's 300 x 1 scaled down by 5, as in `ablation=ensemble`; the SLD* job is the
# `ablation=capacity` job of the same size). Both train with cpu_ensemble's CPU adjustments (focal loss, 64 px
# patches); each is evaluated with its own recipe. The ResNet-18 SLD of the CVPR'22 text: architecture=sld.
# Same as: python src/train.py -m experiment=cpu_ensemble ensemble=60x1 architecture=sld_public,sldstar
defaults:
  - override /experiment: cpu_ensemble  # independent networks, as the paper's ensembles (the quickstart: one network)
  - override /ensemble: 60x1
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      architecture: sld_public,sldstar
