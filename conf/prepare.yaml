# python src/prepare.py: landmark selection, dense mesh, visibility labels (skips stages already done).
defaults:
  - hydra: default    # conf/hydra/default.yaml: run and sweep folders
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
  view_coverage_angle_deg: 30   # reports/view_coverage.md (conf/train.yaml says what it measures); null: none
