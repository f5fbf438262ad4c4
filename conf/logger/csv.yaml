kind: csv
save_dir: null    # null: the run directory
