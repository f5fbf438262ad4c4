# @package data
# The colour cast of augmentation=colour plus wider geometric jitter (neither official): per positive patch the
# virtual camera turned by up to +-0.3 rad about each axis and its focal length scaled by 0.75-1.33 (official:
# +-0.1 rad, 0.9-1.1; sldstar.data.patches.PatchSampler). For query sessions under other light and from views the
# training walk lacks. Each value set once, not tuned; chosen over the recipe on the val sessions that see those
# two failures (seed 2 lit like its test session, seed 6 walking far from the training views), and checked on seed 7
# (both): docs/cpu_training.md, "Colour cast and wider jitter together".
colour_stops: 1.0
rotation_range: 0.3
focal_range: [0.75, 1.33]
