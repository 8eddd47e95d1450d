"""Stand-in of a facebookresearch/dinov3 checkout's hubconf.py (dino.txt entry only)."""

dependencies = ["torch"]


def dinov3_vitl16_dinotxt_tet1280d20h24l(*, pretrained=True, weights="LVTD2300M", backbone_weights="LVD1689M",
                                         bpe_path_or_url="bpe_simple_vocab_16e6.txt.gz", check_hash=False):
    import os

    from upstream_standins.dinotxt import DINOTxt, Tokenizer

    for path in (weights, backbone_weights, bpe_path_or_url):
        if not os.path.isfile(path):
            raise FileNotFoundError(path)
    return DINOTxt(), Tokenizer()
