# @package _global_
# SLD (ResNet-18, 1/4, upsampling) vs SLD* (EfficientNet-Lite0, 1/8) at equal landmarks (quick: the quickstart).
# Same as: python src/train.py -m architecture=sld,sldstar
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      architecture: sld,sldstar
