# SLD* (paper section 3.2): EfficientNet features at 1/8 (320 ch), four dilated 3x3 branches of 80 ch, a 1x1 conv to
# one heatmap per landmark, no upsampling.
architecture: sldstar
output_stride: 8
branch_channels: 80
dilations: [1, 2, 3, 4]
# backbone: (x - mean) / std with the mean/std the backbone's weights were trained with (0.5 / 0.5 for the
# ImageNet EfficientNet-Lite0); none: the official code's [0, 1] input (it feeds the TF weights unnormalised)
normalize_input: backbone
output_activation: none # none: the raw linear output is the heatmap (official); sigmoid: for loss=focal
