"""Stand-in for ``mapanything.utils.hf_utils.hf_helpers``: local-only model set-up.

Behaviour kept from upstream, because the adapter depends on it:

- ``init_hydra_config`` clears the global Hydra instance and initialises it on the
  config folder given, relative to *this* file, and leaves it initialised there;
- ``initialize_mapanything_local`` takes ``model_str`` / ``model_config`` from the
  JSON file when it names them, else from ``local_config`` with the Hydra values as
  the (eagerly evaluated) defaults, so a ``???`` in the Hydra config raises
  ``MissingMandatoryValue`` even when ``local_config`` has ``model_str``;
- the state dict is loaded with ``strict`` from ``local_config`` (default False);
  ``.safetensors`` through safetensors, anything else through ``torch.load`` with
  ``weights_only=False``.
"""

from __future__ import annotations

import json
import os


def init_hydra_config(config_path, overrides=None):
    import hydra

    folder = os.path.relpath(os.path.dirname(config_path), os.path.dirname(__file__))
    name = os.path.splitext(os.path.basename(config_path))[0]
    hydra.core.global_hydra.GlobalHydra.instance().clear()
    hydra.initialize(version_base=None, config_path=folder)
    return hydra.compose(config_name=name, overrides=overrides) if overrides is not None else hydra.compose(config_name=name)


def initialize_mapanything_local(local_config, device):
    if "path" not in local_config or "checkpoint_path" not in local_config:
        raise ValueError("local_config must provide both 'path' and 'checkpoint_path'")
    import torch

    from mapanything.models import init_model

    cfg = init_hydra_config(local_config["path"], overrides=local_config.get("config_overrides"))
    from_json = {}
    json_path = local_config.get("config_json_path")
    if json_path:
        if not os.path.exists(json_path):
            raise FileNotFoundError(f"Config JSON not found: {json_path}")
        with open(json_path) as fh:
            from_json = json.load(fh)
    model_str = from_json.get("model_str")
    model_config = from_json.get("model_config")
    if model_str is None:
        model_str = local_config.get("model_str", cfg.model.model_str)  # default evaluated first
    if model_config is None:
        model_config = local_config.get("model_config", cfg.model.model_config)
    model = init_model(
        model_str=model_str,
        model_config=model_config,
        torch_hub_force_reload=local_config.get("torch_hub_force_reload", False),
    )
    ckpt = local_config["checkpoint_path"]
    if not os.path.exists(ckpt):
        raise FileNotFoundError(f"Checkpoint not found: {ckpt}")
    if ckpt.endswith(".safetensors"):
        from safetensors.torch import load_file

        state = load_file(ckpt)
    else:
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
    if isinstance(state, dict):
        state = state.get("model", state.get("state_dict", state))
    model.load_state_dict(state, strict=local_config.get("strict", False))
    return model.to(device).eval()
