"""Stand-in for ``sam2.sam2_video_predictor.SAM2VideoPredictor``.

The video-predictor methods with upstream's signatures; each object's mask is its
prompt box moving by ``shift`` pixels per frame (logit ``5 + obj_id`` inside,
``-5`` outside), yielded as ``(frame_idx, obj_ids, video_res_masks (O, 1, H, W))``.
"""

from pathlib import Path

import numpy as onp
import torch

from sam2.modeling.sam2_base import SAM2Base


class SAM2VideoPredictor(SAM2Base):
    def __init__(self, fill_hole_area=0, non_overlap_masks=False, clear_non_cond_mem_around_input=False,
                 add_all_frames_to_correct_as_cond=False, **kwargs):
        super().__init__(fill_hole_area=fill_hole_area, **kwargs)
        self.prompts, self.passes = {}, []

    @torch.inference_mode()
    def init_state(self, video_path, offload_video_to_cpu=False, offload_state_to_cpu=False,
                   async_loading_frames=False):
        import cv2

        frames = sorted(Path(video_path).glob("*.jpg"))
        video = [cv2.imread(str(p)) for p in frames]
        return {"num_frames": len(frames), "video_height": video[0].shape[0],
                "video_width": video[0].shape[1], "obj_ids": []}

    def reset_state(self, inference_state):
        self.prompts = {}
        inference_state["obj_ids"].clear()

    @torch.inference_mode()
    def add_new_points_or_box(self, inference_state, frame_idx, obj_id, points=None, labels=None,
                              clear_old_points=True, normalize_coords=True, box=None):
        self.prompts[obj_id] = (frame_idx, onp.asarray(box, float))
        if obj_id not in inference_state["obj_ids"]:
            inference_state["obj_ids"].append(obj_id)
        return frame_idx, list(inference_state["obj_ids"]), None

    def box_at(self, obj_id, t):
        f0, box = self.prompts[obj_id]
        dx, dy = self.shift
        return box + (t - f0) * onp.array([dx, dy, dx, dy], float)

    @torch.inference_mode()
    def propagate_in_video(self, inference_state, start_frame_idx=None, max_frame_num_to_track=None,
                           reverse=False):
        if not self.prompts:
            raise RuntimeError("No input points or masks are provided for any object; please add inputs first.")
        n, h, w = inference_state["num_frames"], inference_state["video_height"], inference_state["video_width"]
        self.passes.append((start_frame_idx, reverse))
        order = range(start_frame_idx, -1, -1) if reverse else range(start_frame_idx, n)
        for t in order:
            ids = list(inference_state["obj_ids"])
            logits = torch.full((len(ids), 1, h, w), -5.0)
            for k, oid in enumerate(ids):
                x0, y0, x1, y1 = self.box_at(oid, t).round().astype(int)
                logits[k, 0, max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = 5.0 + oid
            yield t, ids, logits
