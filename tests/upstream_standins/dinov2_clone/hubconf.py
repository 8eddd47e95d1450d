"""Stand-in of a facebookresearch/dinov2 checkout's hubconf.py: the backbones that
MapAnything's DINOv2 encoder (UniCeption) asks torch.hub for. ``pretrained=True``
would download weights, so the stand-in refuses it."""

dependencies = ["torch"]


def _backbone(pretrained):
    import torch

    if pretrained:
        raise RuntimeError("stand-in DINOv2: pretrained=True would download weights")

    class Backbone(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.mask_token = torch.nn.Parameter(torch.zeros(1, 4))
            self.proj = torch.nn.Linear(3, 4)

    return Backbone()


def dinov2_vitg14(*, pretrained=True, **kwargs):
    return _backbone(pretrained)


def dinov2_vitl14(*, pretrained=True, **kwargs):
    return _backbone(pretrained)
