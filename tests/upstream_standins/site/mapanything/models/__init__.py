"""Stand-in for ``mapanything.models``: ``init_model`` and a ``MapAnything`` whose
``infer`` has upstream's signature, view validation and per-view outputs.

``infer`` returns, per view, the keys upstream documents with their shapes
(``metric_scaling_factor`` is ``(B, 1)``, as the scale head emits it, although the
docstring upstream says ``(B,)``); geometry is the known scene, already multiplied by
the metric factor, in the world frame ``world`` (cam2world, xyzw quaternions, every
other one with a flipped sign), with the dense outputs zeroed outside ``mask``.
"""

from __future__ import annotations

from typing import Any, Dict, List

import numpy as onp
import torch
from omegaconf import OmegaConf

from upstream_standins import scene

ALLOWED_VIEW_KEYS = {
    "img", "data_norm_type", "depth_z", "ray_directions", "intrinsics", "camera_poses",
    "is_metric_scale", "true_shape", "idx", "instance",
}
REQUIRED_VIEW_KEYS = {"img", "data_norm_type"}


def _validate(views):
    if not views:
        raise ValueError("At least one view must be provided")
    for i, view in enumerate(views):
        bad = set(view) - ALLOWED_VIEW_KEYS
        if bad:
            raise ValueError(f"View {i} contains invalid keys: {bad}. Allowed keys are: {sorted(ALLOWED_VIEW_KEYS)}")
        missing = REQUIRED_VIEW_KEYS - set(view)
        if missing:
            raise ValueError(f"View {i} missing required keys: {missing}")
        if "intrinsics" in view and "ray_directions" in view:
            raise ValueError(f"View {i} contains conflicting keys: ['intrinsics', 'ray_directions']")


class MapAnything(torch.nn.Module):
    """The model class ``init_model("mapanything", ...)`` builds (stand-in network).

    ``scenes[b][i]`` is the camera-to-room pose of view ``i`` of batch element ``b``
    (default: :func:`upstream_standins.scene.sliding_poses` for every element).
    The metric factor is the parameter ``scale_head.weight`` (so a checkpoint that is
    not loaded shows in the outputs).
    """

    def __init__(self, name, encoder_config, info_sharing_config=None, pred_head_config=None,
                 geometric_input_config=None, use_register_tokens_from_encoder=True,
                 info_sharing_mlp_layer_str="swiglufused", pretrained_checkpoint_path=None,
                 load_specific_pretrained_submodules=False, specific_pretrained_submodules=None,
                 torch_hub_force_reload=False):
        super().__init__()
        self.name = name
        self.encoder_config = dict(encoder_config)
        self.geometric_input_config = geometric_input_config
        self.torch_hub_force_reload = torch_hub_force_reload
        # As UniCeption's DINOv2 encoder: the backbone comes from torch.hub whatever
        # uses_torch_hub says (that flag only decides whether force_reload is passed on).
        size = self.encoder_config.get("size", "giant")
        hub_name = {"giant": "dinov2_vitg14", "large": "dinov2_vitl14"}[size]
        self.encoder = torch.hub.load("facebookresearch/dinov2", hub_name, force_reload=torch_hub_force_reload,
                                      pretrained=True)
        del self.encoder.mask_token
        self.scale_head = torch.nn.Linear(1, 1, bias=False)
        torch.nn.init.uniform_(self.scale_head.weight, 10.0, 20.0)  # "random" until loaded
        self.scenes = None
        self.calls: List[Dict[str, Any]] = []
        self.world = scene.WORLD
        self.out_dtype = torch.float32

    @torch.inference_mode()
    def infer(
        self,
        views: List[Dict[str, Any]],
        memory_efficient_inference: bool = True,
        minibatch_size: int = None,
        use_amp: bool = True,
        amp_dtype: str = "bf16",
        apply_mask: bool = True,
        mask_edges: bool = True,
        edge_normal_threshold: float = 5.0,
        edge_depth_threshold: float = 0.03,
        apply_confidence_mask: bool = False,
        confidence_percentile: float = 10,
        ignore_calibration_inputs: bool = False,
        ignore_depth_inputs: bool = False,
        ignore_pose_inputs: bool = False,
        ignore_depth_scale_inputs: bool = False,
        ignore_pose_scale_inputs: bool = False,
        use_multiview_confidence: bool = False,
        multiview_conf_depth_abs_thresh: float = 0.02,
        multiview_conf_depth_rel_thresh: float = 0.02,
    ) -> List[Dict[str, torch.Tensor]]:
        _validate(views)
        self.calls.append({"views": views, "memory_efficient_inference": memory_efficient_inference,
                           "minibatch_size": minibatch_size, "amp_dtype": amp_dtype})
        factor = float(self.scale_head.weight.reshape(()))
        b = views[0]["img"].shape[0]
        scenes = self.scenes or [scene.sliding_poses(len(views)) for _ in range(b)]
        out = []
        for i, view in enumerate(views):
            img = view["img"]
            if img.shape[0] != b:
                raise ValueError(f"View {i}: batch size {img.shape[0]}, view 0 has {b}")
            _, _, h, w = img.shape
            k = scene.intrinsics(h, w)
            rows: Dict[str, list] = {key: [] for key in (
                "cam_quats", "cam_trans", "camera_poses", "pts3d_cam", "pts3d", "depth_z",
                "depth_along_ray", "ray_directions", "intrinsics", "conf", "mask")}
            for j in range(b):
                pose = self.world @ scenes[j][i]
                q = scene.xyzw(pose[:3, :3])
                rows["cam_quats"].append(-q if (i + j) % 2 else q)
                rows["cam_trans"].append(pose[:3, 3])
                rows["camera_poses"].append(pose)
                d = scene.depth(i + j, h, w)
                pc = scene.cam_points(d, k)
                m = onp.ones((h, w, 1), bool)
                m[0, :3] = False
                keep = m if apply_mask else onp.ones_like(m)
                rows["pts3d_cam"].append(pc * keep)
                rows["pts3d"].append(scene.apply(pose, pc) * keep)
                rows["depth_z"].append(d[..., None] * keep)
                rows["depth_along_ray"].append(onp.linalg.norm(pc, axis=-1, keepdims=True) * keep)
                rows["ray_directions"].append(pc / onp.linalg.norm(pc, axis=-1, keepdims=True))
                rows["intrinsics"].append(k)
                rows["conf"].append(1.0 + 0.01 * d)
                rows["mask"].append(m)
            res = {key: torch.tensor(onp.stack(v)).to(torch.bool if key == "mask" else self.out_dtype)
                   for key, v in rows.items()}
            res["non_ambiguous_mask"] = res["mask"][..., 0].clone()
            res["img_no_norm"] = img.permute(0, 2, 3, 1).to(self.out_dtype)
            res["metric_scaling_factor"] = torch.full((b, 1), factor, dtype=self.out_dtype)
            out.append(res)
        return out


def model_factory(model_str, **kwargs):
    models = {"mapanything": MapAnything}
    if model_str not in models:
        raise ValueError(f"Unknown model: {model_str}")
    return models[model_str](**kwargs)


def init_model(model_str: str, model_config, torch_hub_force_reload: bool = False):
    return model_factory(model_str, torch_hub_force_reload=torch_hub_force_reload,
                         **OmegaConf.to_container(model_config, resolve=True))
