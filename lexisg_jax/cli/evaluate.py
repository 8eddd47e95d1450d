"""``lexisg eval``: score a saved output folder against a dataset's ground truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import EXIT_OK, UserError, _heavy_start, _print
from .outputs import _summary


def cmd_eval(args: argparse.Namespace) -> int:
    from ..io.frame_scan import scan_input

    out = Path(args.output)
    if not (out / "scene_graph").is_dir():
        raise UserError(f"{out}: no scene_graph/ folder (not an output of 'lexisg run' or 'lexisg demo')")
    if args.gt is None:
        gt = out / "dataset"
        if not gt.is_dir():
            raise UserError(f"--gt: required ({out} holds no dataset/ folder; the demo writes one there)")
    else:
        gt = Path(args.gt)
        if not gt.is_dir():
            raise UserError(f"--gt {gt}: ground-truth dataset folder does not exist")
    if scan_input(gt)["kind"] != "dataset":
        raise UserError(f"--gt {gt}: not a lexisg-rgbd dataset folder (no meta.json)")
    _heavy_start()
    from ..export import load_map
    from ..io.dataset import load_dataset
    from ..mapper.evaluation import score_dataset

    result = load_map(out / "scene_graph")
    scores = score_dataset(result, load_dataset(gt))
    if args.json:
        _print(json.dumps(scores.as_dict(), indent=1))
    else:
        for line in _summary(result, scores):
            _print(line)
    return EXIT_OK
