# Where data, prepared artifacts and trained models live. Relative paths are relative to the directory
# you launch from (Hydra does not change the working directory: version_base 1.3).
data_dir: ${oc.env:SLDSTAR_DATA_DIR,data}
models_dir: ${oc.env:SLDSTAR_MODELS_DIR,${paths.data_dir}/models}
cache_dir: ${oc.env:SLDSTAR_CACHE_DIR,${paths.data_dir}/cache}
