defaults:
  - default
  - encoder: dinov2_giant_24_layers
  - task: images_only

model_str: "mapanything"
model_config:
  name: "mapanything"
  encoder_config: ${model.encoder}
  geometric_input_config: ${model.task}
  use_register_tokens_from_encoder: True
  info_sharing_mlp_layer_str: "swiglufused"
data_norm_type: ${model.encoder.data_norm_type}
