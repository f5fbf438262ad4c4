# TensorBoard event files, no account or network: `tensorboard --logdir data/tensorboard` (docs/dashboards.md).
kind: tensorboard
save_dir: ${paths.data_dir}/tensorboard
experiment: null    # null: the sweep (in a multirun) or the ensemble; runs of one experiment share a folder
