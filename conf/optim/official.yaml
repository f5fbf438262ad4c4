# The official recipe (official train.py, train_patches): summed MSE, AdamW 1e-3 (eps 1e-4, wd 0.01), StepLR 40 epochs x 0.5.
loss: mse            # mse (official) or focal (set by the loss=focal group, with model.output_activation=sigmoid)
lr: 1.0e-3
betas: [0.9, 0.999]
eps: 1.0e-4
weight_decay: 0.01
lr_step_epochs: 40
lr_gamma: 0.5
min_lr: 5.0e-5
loss_reduction: sum
grad_spike_threshold: 1.0e4
# decay of an exponential moving average of the weights, updated every step, which validation, best.ckpt and
# the ensemble use (Lightning's EMAWeightAveraging); null: the weights as trained (the official code)
ema_decay: null
