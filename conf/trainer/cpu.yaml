# Arguments of lightning.Trainer (anything it accepts can be added here or on the command line).
accelerator: cpu
devices: 1
precision: auto      # bf16-mixed where the CPU has native bf16 (AVX512-BF16 / AMX), else 32-true (sldstar.models.precision)
max_epochs: 4
max_steps: -1
max_time: null        # e.g. "00:01:30:00" (DD:HH:MM:SS) stops a member after that long
limit_train_batches: 1.0
check_val_every_n_epoch: 1
log_every_n_steps: 5
enable_progress_bar: true
deterministic: false
