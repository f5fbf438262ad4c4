# The public SLD (branch main of microsoft/SceneLandmarkLocalization; the paper's Table 4 row "SLD (public, 300)"):
# SLD*'s network (EfficientNet-Lite0, 4 x 80 dilated branches, a 1x1 conv, no upsampling) at 4x output stride.
defaults:
  - sldstar
  - _self_
architecture: sld_public
output_stride: 4
