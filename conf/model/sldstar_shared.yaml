# A shared-backbone ensemble (not in the paper): SLD*'s backbone once, and one SLD* head (4 dilated 3x3 branches of
# 80 ch + a 1x1 conv) per part of the a x b partition, trained together as one network. Alternative to b independent
# SLD* networks at the same landmarks: `python src/train.py model=sldstar_shared ensemble=20x3` (docs/speed.md).
defaults:
  - sldstar
  - _self_
architecture: sldstar_shared
num_heads: ${ensemble.num_members}   # one head per part: ensemble a x b has b heads of a landmarks
