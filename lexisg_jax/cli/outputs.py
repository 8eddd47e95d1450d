"""The output folder of ``run`` and ``demo``: refusing or clearing it, scoring, writing
the map and its pictures, and the summary lines printed at the end."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

from ..errors import LexisgError
from .common import UserError


def _failure_reason(result: Any) -> str:
    """The first failed room's reason, for the one-line error when no room was mapped."""
    failed = result.failed_rooms()
    return f": {failed[0].reason}" if failed else ""


#: Everything a run or demo writes into --out (what --overwrite may remove).
OUTPUT_NAMES = ("scene_graph", "ply", "openlex3d", "keyframes.tum", "dsg.json", "metrics.json",
                "map_top_down.png", "room_timeline.png", "map.rrd", "dataset")


def _prepare_out(out: Path, overwrite: bool, inputs: Sequence[Path] = ()) -> None:
    """Refuse a non-empty ``out`` unless ``overwrite``; then clear the previous outputs
    (only names lexisg writes: a folder holding anything else is refused)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: is a file, expected a folder")
    for src in inputs:
        if src.resolve() == out.resolve() or out.resolve() in src.resolve().parents:
            raise UserError(f"--out {out}: holds the input {src}; write the outputs to another folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"--out {out}: folder exists and is not empty; pass --overwrite to replace "
                            "its previous outputs, or choose another folder")
        foreign = sorted(p.name for p in out.iterdir() if p.name not in OUTPUT_NAMES)
        if foreign:
            raise UserError(f"--out {out}: --overwrite clears only lexisg outputs, but the folder also holds "
                            f"{foreign[0]!r}" + (f" and {len(foreign) - 1} more" if len(foreign) > 1 else "")
                            + "; choose another folder")
        import shutil

        for p in out.iterdir():
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _summary(result: Any, scores: Any = None, label: str = "", injected: Sequence[frozenset] = ()) -> List[str]:
    rooms = result.live_rooms()
    failed = result.failed_rooms()
    lines = [
        f"rooms: {len(rooms)} in the map ({len(result.rooms)} batches reconstructed, "
        f"{sum(1 for r in result.rooms if r.merged_from)} loop-closure merges, {len(failed)} failed)",
        f"objects: {sum(r.objects.count for r in rooms)}",
        f"edges: {len(result.live_edges())} ({sum(1 for e in result.live_edges() if e.kind == 1)} loop closure)",
        f"mapper time: {result.timing.mapper:.1f} s for {result.timing.frames} frames "
        f"(front end {result.timing.front_end:.1f} s excluded; optimiser {result.timing.optimizer:.1f} s)",
    ]
    for r in failed:
        why = r.reason
        if frozenset(int(i) for i in r.frame_ids.tolist()) in set(injected):
            why += " [injected on purpose by the simulated front end: --inject-failures]"
        lines.append(f"  failed room {r.id} (frames {r.segment[0]}..{r.segment[1]}): {why}")
    if scores is not None:
        lines.append(f"ATE RMSE{label}: {scores.ate_rmse:.4f} m over {scores.keyframes} keyframes (Sim(3)-aligned, evo's method)")
        if scores.chamfer is not None:
            lines.append(f"chamfer distance: {scores.chamfer:.4f} m (accuracy {scores.accuracy:.4f}, completion {scores.completion:.4f})")
        if scores.room_precision is not None:
            lines.append(f"room precision / recall (Hydra): {scores.room_precision:.3f} / {scores.room_recall:.3f}")
    return lines


def _finish(result: Any, out: Path, dataset: Any, progress: bool, title: str) -> Tuple[Any, Dict[str, Any], List[Path]]:
    """Score (when ``dataset`` has ground truth), export and draw, with a step bar.
    Returns ``(scores or None, written, pictures)``."""
    from tqdm.auto import tqdm

    from ..export import export_all
    from ..mapper.evaluation import score_dataset
    from ..viz import plot_timeline, plot_top_down

    steps = (["scoring against the ground truth"] if dataset is not None else []) + ["writing outputs", "drawing pictures"]
    bar = tqdm(total=len(steps), desc="finishing", unit="step", disable=not progress,
               bar_format="{desc}: {n}/{total} steps [{elapsed}]")
    scores = None
    if dataset is not None:
        bar.set_description_str(f"finishing: {steps[0]}")
        try:
            scores = score_dataset(result, dataset)
        except LexisgError as err:  # the map is still written; the reason is printed whole
            sys.stderr.write(f"lexisg: scoring skipped: {err}\n")
        bar.update(1)
    bar.set_description_str("finishing: writing outputs")
    written = export_all(result, out)
    bar.update(1)
    bar.set_description_str("finishing: drawing pictures")
    align = None if scores is None else scores.alignment
    gt_positions = None if dataset is None else dataset.poses_c2w[:, :3, 3]
    if scores is not None:
        title += f", ATE {scores.ate_rmse:.3f} m"
    figs = [
        plot_top_down(result, out / "map_top_down.png", gt_positions=gt_positions, align=align,
                      title=f"LEXI-SG map, top-down ({title})"),
        plot_timeline(result, out / "room_timeline.png",
                      gt_room_ids=None if dataset is None else dataset.room_ids,
                      title="Room segmentation timeline"),
    ]
    bar.update(1)
    bar.set_description_str("finishing")
    bar.close()
    return scores, written, figs


def _outputs_line(out: Path, written: Dict[str, Any], figs: Sequence[Path], extra: Sequence[str] = ()) -> str:
    return (f"outputs in {out}/: " + ", ".join(
        [*extra, "scene_graph/", f"ply/ ({len(written['ply']['rooms'])} rooms, {len(written['ply']['objects'])} "
         "objects, map.ply)", "keyframes.tum", "openlex3d/", *(["dsg.json"] if "spark_dsg" in written else []),
         *(["metrics.json"] if (out / "metrics.json").is_file() else []), *(f.name for f in figs)]))


def _write_metrics(out: Path, metrics: Dict[str, Any]) -> None:
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1), encoding="utf-8")
