# @package _global_
# The paper's label-quality claim (section 3.3): labels from the mesh vs SfM tracks vs the official depth+normal code.
# Same as: python src/train.py -m visibility=mesh,sfm,sfm_depth
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      visibility: mesh,sfm,sfm_depth
