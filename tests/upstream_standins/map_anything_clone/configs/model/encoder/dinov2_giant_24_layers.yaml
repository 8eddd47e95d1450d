encoder_str: "dinov2"
name: "dinov2_giant_24_layers"
data_norm_type: "dinov2"
size: "giant"
with_registers: False
uses_torch_hub: True
keep_first_n_layers: 24
