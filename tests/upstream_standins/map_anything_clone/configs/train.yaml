# Stand-in of map-anything's configs/train.yaml: the same defaults list shape for the
# groups the model loading reads (machine, model), nothing else.
defaults:
  - machine: aws
  - model: default
  - _self_

root_data_dir: ${machine.root_data_dir}
