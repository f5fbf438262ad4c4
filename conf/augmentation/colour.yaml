# @package data
# The official colour offsets (data.photometric, kept) plus a colour cast (not official): per training patch each
# channel's linear light (sRGB taken as gamma 2.2) times 2^(c (2U - 1)), one U per channel
# (sldstar.data.patches.PatchSampler). For query sessions under light of other colours than the training ones (the
# synthetic test session's tinted bulbs; daylight against lamps). c was set once from the scene generator's light
# colours, not tuned; measured in docs/cpu_training.md.
colour_stops: 0.5   # each channel up to half a stop darker or brighter, so channel ratios change by up to one stop
