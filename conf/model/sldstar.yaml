# SLD* (paper section 3.2): EfficientNet features at 1/8 (320 ch), four dilated 3x3 branches of 80 ch, a 1x1 conv to
# one heatmap per landmark, no upsampling.
architecture: sldstar
output_stride: 8
branch_channels: 80
dilations: [1, 2, 3, 4]
normalize_input: none   # the official code feeds [0, 1] images without mean/std normalisation
output_activation: none # none: the raw linear output is the heatmap (official); sigmoid: for loss=focal
