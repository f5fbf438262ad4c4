# python src/baseline.py [scene=...] [baseline.retrieval.top_k=...]: structure-based localization with SIFT
# (hloc-style: SIFT map triangulated with the known train poses, bag-of-words retrieval, mutual ratio matching,
# COLMAP absolute pose + refinement). Same scene/paths tree as prepare/train; see docs/baseline.md.
defaults:
  - paths: default
  - scene: synthetic
  - baseline: sift
  - logger: csv
  - _self_
split: test
max_images: null
seed: 0
task: baseline
hydra:
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [paths.data_dir, paths.models_dir, paths.cache_dir, run_dir, hydra.sweep.dir, hydra.run.dir]
  run:
    dir: outputs/${task}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${task}/${now:%Y-%m-%d_%H-%M-%S.%f}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
