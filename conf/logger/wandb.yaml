# Weights & Biases; offline unless you are logged in (wandb login) or set WANDB_MODE=online.
kind: wandb
project: sldstar
mode: auto        # auto: online if an API key is configured, else offline
save_dir: ${paths.data_dir}/wandb
