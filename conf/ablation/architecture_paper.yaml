# @package _global_
# Paper Table 4, "SLD (public, 300)" (44.9 %) vs "SLD* 300" (50.8 %): the public SLD of the official code's branch
# main (architecture=sld_public) and SLD*, one network of 300 landmarks each. The ResNet-18 SLD of the CVPR'22
# text stays an option: architecture=sld.
# Same as: python src/train.py -m experiment=indoor6_sldstar ensemble=300x1 architecture=sld_public,sldstar
defaults:
  - override /experiment: indoor6_sldstar
  - override /ensemble: 300x1
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      architecture: sld_public,sldstar
