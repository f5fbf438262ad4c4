# @package data
# The official colour offsets (data.photometric, kept) plus a camera's exposure error and sensor noise (not
# official), for test sessions under other light than the training ones (scene=synthetic_hard: a dim evening
# session seen through auto-exposure, hence noisy). Per patch: linear light times 2^(s (2U - 1)), then Gaussian
# noise of standard deviation n U per pixel and channel (sldstar.data.patches.PatchSampler). Measured in
# docs/baseline.md.
exposure_stops: 1.0   # up to one stop darker or brighter
noise_std: 0.12       # up to the noise of the darkest auto-exposed images (neighbouring-pixel noise ~0.06-0.11)
