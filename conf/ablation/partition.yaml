# @package _global_
# Paper section 3.4: partition criteria at equal ensemble size (quick CPU variant: the quickstart experiment).
# Same as: python src/train.py -m partition=default,random,kmeans,fps
# experiment=cpu_reference trains all its landmarks as one part: add ensemble=500x2 (the quickstart's) or more parts to compare criteria.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      partition: default,random,kmeans,fps
