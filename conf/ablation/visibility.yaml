# @package _global_
# The paper's label-quality claim (section 3.3): labels from the mesh vs SfM tracks vs the official depth+normal code.
# Same as: python src/train.py -m experiment=cpu_ensemble visibility=mesh,sfm,sfm_depth
defaults:
  - override /experiment: cpu_ensemble  # independent networks, as the paper's ensembles (the quickstart: one network)
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      visibility: mesh,sfm,sfm_depth
