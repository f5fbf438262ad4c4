# python src/prepare.py: landmark selection, dense mesh, visibility labels (skips stages already done).
defaults:
  - paths: default
  - scene: synthetic
  - visibility: mesh
  # every source's own group config, for the sources computed beside the selected one (prepare.sources), so
  # that a source's labels are the same whichever job computes them
  - visibility@prepare.source_configs.mesh: mesh
  - visibility@prepare.source_configs.sfm_depth: sfm_depth
  - _self_
seed: 0
task: prepare
prepare:
  sources: [mesh, sfm, sfm_depth]
  label_quality: true
  pictures: true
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
