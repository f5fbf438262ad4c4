# @package data
# The official photometric jitter only (dataloader/indoor6.py, Indoor6Patches): a colour offset per patch, +-0.1
# on all channels or +-0.01 per channel.
photometric: true
exposure_stops: 0.0
noise_std: 0.0
