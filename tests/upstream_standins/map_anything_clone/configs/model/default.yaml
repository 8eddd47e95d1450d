# As upstream: the model factory string and the data normalisation are mandatory.
model_str: ???
model_config:
  pretrained_checkpoint_path: null
  load_specific_pretrained_submodules: False
  specific_pretrained_submodules: []
pretrained: null
data_norm_type: ???
torch_hub_force_reload: False
