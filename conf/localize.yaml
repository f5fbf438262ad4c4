# python src/localize.py run_dir=<training run or ensemble dir> [solver.weight_exponent=...]
# Evaluates a trained ensemble on a split; heatmap detections are cached so solver-only sweeps skip the networks.
defaults:
  - paths: default
  - solver: prosac
  - logger: csv
  - _self_
run_dir: ???
split: test
inference: sequential   # sequential | batched
device: auto            # auto: cuda if available, else cpu
batch_size: 1
max_images: null
seed: 0
task: localize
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
