# Training patches (official Indoor6Patches, dataloader/indoor6.py): 4 positive + 4 random 96x96 patches per item, 8 items per batch.
patch_size: 96
positives: 4
randoms: 4
batch_size: 8
augment: true
rotation_range: 0.1
focal_range: [0.9, 1.1]
max_outside: 0.25
photometric: true
exposure_stops: 0.0    # sensor jitter (not official), set by the augmentation group: conf/augmentation/
noise_std: 0.0
colour_stops: 0.0      # colour-cast jitter (not official), set by the augmentation group
sigma: null          # heatmap Gaussian sigma in heatmap cells; null = 20 / output_stride (official)
num_workers: 2
channels_last: true # channels-last input and network while training: ~1.25x faster steps on the CPU, faster convs on GPUs
val_max_images: 40   # cap the validation set (full images) to keep per-epoch validation cheap
