"""Stand-in for ``ram.models.ram_plus``: ``torch.load(path, map_location="cpu")``
without ``weights_only`` (as upstream), and ``generate_tag(image)`` returning
upstream's pair ``(["a | b", ...], [chinese tags, ...])``, one string per image."""

import torch


class RAMPlus(torch.nn.Module):
    def __init__(self, image_size=384, vit="swin_l", tags="chair | table"):
        super().__init__()
        self.image_size, self.vit, self.tags = image_size, vit, tags
        self.fc = torch.nn.Linear(4, 1)

    def generate_tag(self, image):
        b = image.shape[0]
        return [self.tags] * b, ["椅子 | 桌子"] * b


def ram_plus(pretrained="", **kwargs):
    model = RAMPlus(**kwargs)
    if pretrained:
        checkpoint = torch.load(pretrained, map_location="cpu")
        model.load_state_dict(checkpoint["model"], strict=False)
    return model
