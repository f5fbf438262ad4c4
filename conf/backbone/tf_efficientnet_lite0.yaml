# Any timm model with features_only works: backbone.name=<timm name>.
name: tf_efficientnet_lite0
pretrained: false    # true loads timm weights (needs network or a pre-filled Hugging Face cache)
stride_mode: surgery # surgery: remove strides like the official code; dilation: timm's output_stride
