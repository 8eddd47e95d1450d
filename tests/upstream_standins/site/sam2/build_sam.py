"""Stand-in for ``sam2.build_sam``: compose the config by name from the global Hydra
instance, override the target to the video predictor, instantiate, load the
checkpoint strictly (``torch.load(..., weights_only=True)["model"]``)."""

import logging

import torch
from hydra import compose
from hydra.utils import instantiate
from omegaconf import OmegaConf

import sam2  # noqa: F401  (initialises Hydra on import, as upstream)


def build_sam2_video_predictor(
    config_file,
    ckpt_path=None,
    device="cuda",
    mode="eval",
    hydra_overrides_extra=[],  # noqa: B006 (upstream's signature)
    apply_postprocessing=True,
    vos_optimized=False,
    **kwargs,
):
    overrides = ["++model._target_=sam2.sam2_video_predictor.SAM2VideoPredictor"]
    extra = list(hydra_overrides_extra)
    if apply_postprocessing:
        extra += [
            "++model.sam_mask_decoder_extra_args.dynamic_multimask_via_stability=true",
            "++model.binarize_mask_from_pts_for_mem_enc=true",
            "++model.fill_hole_area=8",
        ]
    cfg = compose(config_name=config_file, overrides=overrides + extra)
    OmegaConf.resolve(cfg)
    model = instantiate(cfg.model, _recursive_=True)
    if ckpt_path is not None:
        state = torch.load(ckpt_path, map_location="cpu", weights_only=True)["model"]
        missing, unexpected = model.load_state_dict(state)
        if missing or unexpected:
            logging.error(missing or unexpected)
            raise RuntimeError()
    model = model.to(device)
    if mode == "eval":
        model.eval()
    return model
