"""Stand-in of a facebookresearch/dinov2 checkout's hubconf.py (the encoder code
MapAnything's DINOv2 encoder reaches through torch.hub)."""

dependencies = ["torch"]


def dinov2_vitg14(*, pretrained=True, **kwargs):
    import torch

    return torch.nn.Linear(3, 3)
