# @package data
# The official photometric jitter only (dataloader/indoor6.py, Indoor6Patches): a colour offset per patch, +-0.1
# on all channels or +-0.01 per channel. These are the data group's own values (conf/data/default.yaml:
# photometric true, no exposure error, no sensor noise), so this option changes nothing.
