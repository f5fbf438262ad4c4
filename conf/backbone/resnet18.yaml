# Any timm model with features_only works: backbone.name=<timm name>.
name: resnet18
# none: from scratch; hub: timm's download (network or a filled Hugging Face cache). Packaged ImageNet weights
# (pretrained: imagenet, no network) exist for tf_efficientnet_lite0 only.
pretrained: none
stride_mode: surgery # surgery: remove strides like the official code; dilation: timm's output_stride
