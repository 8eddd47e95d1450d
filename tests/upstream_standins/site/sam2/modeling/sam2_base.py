"""Stand-in for ``sam2.modeling.sam2_base.SAM2Base`` (the image model, no video API)."""

import torch


class SAM2Base(torch.nn.Module):
    def __init__(self, image_size=1024, shift=(2, 1), fill_hole_area=0,
                 binarize_mask_from_pts_for_mem_enc=False, sam_mask_decoder_extra_args=None):
        super().__init__()
        self.image_size = image_size
        self.shift = tuple(shift)
        self.fill_hole_area = fill_hole_area
        self.memory_encoder = torch.nn.Linear(2, 2)

    @property
    def device(self):
        return self.memory_encoder.weight.device
