defaults:
  - cpu
  - _self_
fast_dev_run: true
