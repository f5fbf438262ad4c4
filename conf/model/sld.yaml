# SLD (Do et al., CVPR 2022), the baseline: 512-ch features at 1/4, 4 x 128 dilated branches, 1x1 conv,
# transposed-conv upsampling.
architecture: sld
output_stride: 4
branch_channels: 128
feature_channels: 512
dilations: [1, 2, 3, 4]
normalize_input: none
output_activation: none # none (official) | sigmoid (for loss=focal)
