# @package data
# The official colour offsets (data.photometric, kept) plus a colour cast (not official): per training patch each
# channel's linear light (sRGB taken as gamma 2.2) times 2^(c (2U - 1)), one U per channel
# (sldstar.data.patches.PatchSampler). For query sessions under light of other colours than the training ones (the
# synthetic test session's tinted bulbs; daylight against lamps). Measured in docs/cpu_training.md.
# c set once, not tuned: in a test-lit val session (seed 2, +scene.generator.val_light=test) the mean log2 R/G
# ratio of 64 px patches is 0.8 stops off the training sessions'; with c = 1 the ratio of two channels varies by a
# standard deviation of 0.82 stops (the difference of two uniforms on [-1, 1]).
colour_stops: 1.0
