# @package _global_
# Paper section 3.4 at paper scale (1000 landmarks, 125x8) on an Indoor-6 scene, for GPUs.
# Same as: python src/train.py -m experiment=indoor6_sldstar partition=default,random,kmeans,fps
defaults:
  - override /experiment: indoor6_sldstar
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      partition: default,random,kmeans,fps
