accelerator: gpu
devices: 1
precision: 16-mixed
max_epochs: 200
max_steps: -1
max_time: null        # e.g. "00:01:30:00" (DD:HH:MM:SS) stops a member after that long
limit_train_batches: 1.0
check_val_every_n_epoch: 1
log_every_n_steps: 50
enable_progress_bar: true
deterministic: false
