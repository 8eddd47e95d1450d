"""Stand-in for ``groundingdino.util.inference``: ``load_model`` and ``predict``.

``load_model`` calls ``torch.load`` without ``weights_only`` (so torch >= 2.6 loads
with ``weights_only=True``) and loads the state dict non-strictly, as upstream.
``predict`` returns upstream's triple ``(boxes (n, 4) normalised cxcywh, scores (n,),
phrases)``: phrase ``k`` of the caption at a fixed box, score ``0.9 - 0.1 k``.
"""

from typing import List, Tuple

import torch


class _Detector(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = torch.nn.Linear(3, 3)


def load_model(model_config_path: str, model_checkpoint_path: str, device: str = "cuda"):
    open(model_config_path).close()  # SLConfig.fromfile reads it
    model = _Detector()
    checkpoint = torch.load(model_checkpoint_path, map_location="cpu")
    model.load_state_dict(checkpoint["model"], strict=False)
    model.eval()
    return model


def predict(
    model,
    image: torch.Tensor,
    caption: str,
    box_threshold: float,
    text_threshold: float,
    device: str = "cuda",
    remove_combined: bool = False,
) -> Tuple[torch.Tensor, torch.Tensor, List[str]]:
    phrases = [p.strip() for p in caption.lower().strip().rstrip(".").split(" . ") if p.strip()]
    boxes = torch.tensor([[0.2 + 0.25 * k, 0.5, 0.15, 0.2] for k in range(len(phrases))]).reshape(-1, 4)
    scores = torch.tensor([0.9 - 0.1 * k for k in range(len(phrases))])
    keep = scores > box_threshold
    return boxes[keep], scores[keep], [p for p, k in zip(phrases, keep) if k]
