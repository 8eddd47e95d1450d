"""OpenLex3D's open-vocabulary frequency metric (``category_frequency_topn``).

Definition (openlex3d/openlex3d ``openlex3d/core/metric.py``, ``core/categories.py``,
``core/io.py``, ``core/evaluation.py``; see ``shared/notes/metrics.md``):

* A method's output per scene is a *triplet*: ``embeddings.npy`` (objects x D),
  ``index.npy`` (point -> object row) and ``point_cloud.ply`` (points in the GT
  frame). The cloud is voxel downsampled at 5 cm (centroids, Open3D's
  ``voxel_down_sample``) and each kept point takes the feature of the object of its
  nearest original point.
* Each point's labels are the top-N prompts by cosine similarity between its feature
  and the prompts' text features (``argsort(sim)[-N:][::-1]``; N = 5 by default).
* Each GT point takes its nearest predicted point. Per GT point:

  - *excluded* (not counted at all): the object has no label entry or no synonyms,
    or one of its synonyms is an excluded label (wall, floor, ceiling, doorframe,
    ledge, windowledge);
  - ``missing``: the nearest predicted point is farther than 5 cm;
  - otherwise each of its top-N labels is matched (spaces removed, exact string):
    ``synonyms`` > ``depictions`` > ``vis_sim`` (the object's sets), then
    ``clutter`` (a label in those three sets of a neighbouring object listed in the
    object's clutter ids), else ``incorrect``; the point's category is the first of
    ``synonyms, depictions, vis_sim, clutter, missing, incorrect`` that any of its
    labels has.

* ``freq_c = (1 / |O|) sum_objects (#points of the object in c) / (#points of the
  object)`` over the objects that are counted; the six frequencies sum to one.
"""

from __future__ import annotations

import dataclasses
import json
from os import PathLike
from pathlib import Path
from typing import Mapping, Sequence

import numpy as onp
import trimesh
from scipy.spatial import cKDTree

from ..errors import LexisgError
from .geometry import check_points, voxel_downsample

__all__ = [
    "CATEGORIES",
    "DEFAULT_EXCLUDED_LABELS",
    "ObjectLabels",
    "OpenLex3DGroundTruth",
    "PredictionTriplet",
    "FrequencyResult",
    "save_triplet",
    "load_triplet",
    "load_openlex3d_labels",
    "downsample_triplet",
    "top_n_labels",
    "category_frequency_topn",
    "openlex3d_frequencies",
]

SYNONYMS, DEPICTIONS, VIS_SIM, CLUTTER, MISSING, INCORRECT = (
    "synonyms",
    "depictions",
    "vis_sim",
    "clutter",
    "missing",
    "incorrect",
)
#: Category names in priority order (OpenLex3D's ``get_categories``).
CATEGORIES = (SYNONYMS, DEPICTIONS, VIS_SIM, CLUTTER, MISSING, INCORRECT)
#: OpenLex3D's default ``excluded_labels``.
DEFAULT_EXCLUDED_LABELS = ("wall", "floor", "ceiling", "doorframe", "ledge", "windowledge")
#: Distance above which a GT point is ``missing`` (OpenLex3D ``GT_DATA_ASSOCIATION_THR``).
MISSING_DISTANCE = 0.05
_TRIPLET_FILES = ("embeddings.npy", "index.npy", "point_cloud.ply")


def _strip(label: str) -> str:
    return label.replace(" ", "")


@dataclasses.dataclass(frozen=True)
class ObjectLabels:
    """One ground-truth object's label sets (OpenLex3D ``image_attributes``).

    Labels are stored with spaces removed, as OpenLex3D compares them.
    ``clutter`` lists the ids of neighbouring objects whose labels count as clutter.
    """

    synonyms: tuple[str, ...] = ()
    depictions: tuple[str, ...] = ()
    vis_sim: tuple[str, ...] = ()
    clutter: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for f in (SYNONYMS, DEPICTIONS, VIS_SIM):
            object.__setattr__(self, f, tuple(_strip(str(x)) for x in getattr(self, f)))
        object.__setattr__(self, "clutter", tuple(int(x) for x in self.clutter))


@dataclasses.dataclass(frozen=True)
class OpenLex3DGroundTruth:
    """Ground truth in OpenLex3D's form: a labelled cloud plus per-object label sets.

    Attributes
    ----------
    points:
        ``(P, 3)`` ground-truth points (metric frame).
    object_ids:
        ``(P,)`` int object id of each point (ids without an entry in ``objects``,
        e.g. -1 or -100, are not evaluated).
    objects:
        object id -> :class:`ObjectLabels`.

    To build it from a synthetic world: sample each object's surface into
    ``points`` with its id in ``object_ids``, and give each object its class name
    (and aliases) as ``synonyms``, related classes as ``vis_sim``/``depictions``, and
    the ids of touching objects as ``clutter``.
    """

    points: onp.ndarray
    object_ids: onp.ndarray
    objects: Mapping[int, ObjectLabels]

    def __post_init__(self) -> None:
        p = check_points(self.points, "gt.points")
        ids = onp.asarray(self.object_ids)
        if ids.shape != (p.shape[0],) or not onp.issubdtype(ids.dtype, onp.integer):
            raise LexisgError(
                f"gt.object_ids: need {p.shape[0]} integer ids, got shape {ids.shape} {ids.dtype}"
            )
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "object_ids", ids.astype(onp.int64))
        object.__setattr__(self, "objects", dict(self.objects))


def load_openlex3d_labels(path: str | PathLike) -> dict[int, ObjectLabels]:
    """Read OpenLex3D's label json (``dataset.samples[*].object_id/labels.image_attributes``)."""
    name = Path(path).name
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        samples = data["dataset"]["samples"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise LexisgError(f"{name}: not an OpenLex3D label file ({e})") from None
    out = {}
    for k, s in enumerate(samples):
        try:
            attrs = s["labels"]["image_attributes"]
            out[int(s["object_id"])] = ObjectLabels(
                synonyms=attrs.get(SYNONYMS, []),
                depictions=attrs.get(DEPICTIONS, []),
                vis_sim=attrs.get(VIS_SIM, []),
                clutter=attrs.get(CLUTTER, []),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise LexisgError(f"{name}: samples[{k}]: malformed entry ({e})") from None
    return out


# --- the prediction triplet -----------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PredictionTriplet:
    """A method's output: ``embeddings (O, D)``, ``index (N,)`` point -> object, ``points (N, 3)``."""

    embeddings: onp.ndarray
    index: onp.ndarray
    points: onp.ndarray

    def __post_init__(self) -> None:
        emb = onp.asarray(self.embeddings)
        idx = onp.asarray(self.index)
        pts = check_points(self.points, "triplet.points")
        if emb.ndim != 2:
            raise LexisgError(f"triplet.embeddings: must be (objects, D), got {emb.shape}")
        if idx.shape != (pts.shape[0],) or not onp.issubdtype(idx.dtype, onp.integer):
            raise LexisgError(
                f"triplet.index: need {pts.shape[0]} integer object indices, got {idx.shape} {idx.dtype}"
            )
        bad = onp.flatnonzero((idx < 0) | (idx >= emb.shape[0]))
        if bad.size:
            raise LexisgError(
                f"triplet.index[{int(bad[0])}]: object {int(idx[bad[0]])} not in 0..{emb.shape[0] - 1}"
            )
        object.__setattr__(self, "embeddings", emb)
        object.__setattr__(self, "index", idx.astype(onp.int64))
        object.__setattr__(self, "points", pts)


def save_triplet(directory: str | PathLike, triplet: PredictionTriplet) -> None:
    """Write ``embeddings.npy``, ``index.npy`` and ``point_cloud.ply`` (float64) into ``directory``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    onp.save(d / "embeddings.npy", triplet.embeddings)
    onp.save(d / "index.npy", triplet.index)
    _write_ply_double(d / "point_cloud.ply", triplet.points)


def _write_ply_double(path: Path, points: onp.ndarray) -> None:
    """Binary little-endian PLY with float64 ``x y z`` (trimesh's exporter writes
    float32, which would not round-trip; trimesh and Open3D both read this)."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {points.shape[0]}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(onp.ascontiguousarray(points, dtype="<f8").tobytes())


def load_triplet(directory: str | PathLike) -> PredictionTriplet:
    """Read a triplet written by :func:`save_triplet` (or by an OpenLex3D method)."""
    d = Path(directory)
    for f in _TRIPLET_FILES:
        if not (d / f).exists():
            raise LexisgError(f"{d.name}/{f}: missing")
    cloud = trimesh.load(d / "point_cloud.ply", process=False)
    points = onp.asarray(getattr(cloud, "vertices", onp.zeros((0, 3))), dtype=onp.float64)
    index = onp.load(d / "index.npy")
    if index.shape != (points.shape[0],):
        raise LexisgError(
            f"{d.name}/index.npy: {index.shape[0] if index.ndim else 0} entries for "
            f"{points.shape[0]} points in point_cloud.ply"
        )
    return PredictionTriplet(onp.load(d / "embeddings.npy"), index.astype(onp.int64), points)


def downsample_triplet(
    triplet: PredictionTriplet, voxel_size: float = 0.05
) -> tuple[onp.ndarray, onp.ndarray]:
    """Voxel-downsampled points and the feature of each (its nearest original point's object).

    Returns ``(points (V, 3), features (V, D))``.
    """
    down, _ = voxel_downsample(triplet.points, voxel_size)
    _, nearest = cKDTree(triplet.points).query(down, k=1)
    return down, triplet.embeddings[triplet.index[nearest]]


def top_n_labels(
    features: onp.ndarray, text_features: onp.ndarray, prompts: Sequence[str], top_n: int = 5
) -> onp.ndarray:
    """``(V, top_n)`` prompts with the highest cosine similarity, best first."""
    f = onp.asarray(features, dtype=onp.float64)
    t = onp.asarray(text_features, dtype=onp.float64)
    if t.ndim != 2 or t.shape[0] != len(prompts) or t.shape[1] != f.shape[1]:
        raise LexisgError(
            f"text_features: need ({len(prompts)}, {f.shape[1]}), got {t.shape}"
        )
    if not 1 <= top_n <= len(prompts):
        raise LexisgError(f"top_n: must be in 1..{len(prompts)}, got {top_n}")
    fn = onp.maximum(onp.linalg.norm(f, axis=1, keepdims=True), 1e-8)
    tn = onp.maximum(onp.linalg.norm(t, axis=1, keepdims=True), 1e-8)
    sim = (f / fn) @ (t / tn).T
    order = onp.argsort(sim, axis=1)[:, -top_n:][:, ::-1]
    return onp.asarray(prompts, dtype=object)[order]


@dataclasses.dataclass(frozen=True)
class FrequencyResult:
    """OpenLex3D category frequencies.

    ``freqs[c]`` for ``c in CATEGORIES`` (summing to 1 over counted objects);
    ``point_categories`` is the category of each GT point (``"none"`` if excluded);
    ``num_objects`` the number of objects averaged over.
    """

    freqs: dict[str, float]
    point_categories: onp.ndarray
    num_objects: int


def _label_category(labels: ObjectLabels, gt: OpenLex3DGroundTruth, query: str) -> str:
    q = _strip(query)
    if q in labels.synonyms:
        return SYNONYMS
    if q in labels.depictions:
        return DEPICTIONS
    if q in labels.vis_sim:
        return VIS_SIM
    for cid in labels.clutter:
        other = gt.objects.get(cid)
        if other is not None and (q in other.synonyms or q in other.depictions or q in other.vis_sim):
            return CLUTTER
    return INCORRECT


def category_frequency_topn(
    pred_points: onp.ndarray,
    pred_labels: onp.ndarray,
    gt: OpenLex3DGroundTruth,
    excluded_labels: Sequence[str] = DEFAULT_EXCLUDED_LABELS,
    missing_distance: float = MISSING_DISTANCE,
) -> FrequencyResult:
    """OpenLex3D's ``category_frequency_topn`` on labelled predicted points.

    Parameters
    ----------
    pred_points:
        ``(V, 3)`` predicted (downsampled) points.
    pred_labels:
        ``(V, N)`` each point's top-N labels, best first.
    gt:
        The ground truth.
    """
    pts = check_points(pred_points, "pred_points")
    labels = onp.asarray(pred_labels, dtype=object)
    if labels.ndim == 1:
        labels = labels[:, None]
    if labels.shape[0] != pts.shape[0]:
        raise LexisgError(f"pred_labels: {labels.shape[0]} rows for {pts.shape[0]} points")
    if pts.shape[0] == 0:
        raise LexisgError("pred_points: empty prediction")
    dist, nearest = cKDTree(pts).query(gt.points, k=1)
    excluded = {_strip(x) for x in excluded_labels}
    counted: dict[int, bool] = {}
    for oid, lab in gt.objects.items():
        counted[oid] = bool(lab.synonyms) and not (excluded & set(lab.synonyms))
    ids = gt.object_ids
    uniq, counts = onp.unique(ids, return_counts=True)
    count_of = dict(zip(uniq.tolist(), counts.tolist()))
    sums = {c: 0.0 for c in CATEGORIES}
    cats = onp.empty(ids.shape[0], dtype=object)
    cache: dict[tuple[int, str], str] = {}
    used: set[int] = set()
    for p in range(ids.shape[0]):
        oid = int(ids[p])
        if not counted.get(oid, False):
            cats[p] = "none"
            continue
        used.add(oid)
        if dist[p] > missing_distance:
            cat = MISSING
        else:
            found = set()
            for q in labels[nearest[p]]:
                key = (oid, str(q))
                if key not in cache:
                    cache[key] = _label_category(gt.objects[oid], gt, str(q))
                found.add(cache[key])
            cat = next(c for c in CATEGORIES if c in found)
        cats[p] = cat
        sums[cat] += 1.0 / count_of[oid]
    if not used:
        raise LexisgError("gt: no object is evaluated (none has synonyms outside the excluded labels)")
    n = len(used)
    return FrequencyResult({c: sums[c] / n for c in CATEGORIES}, cats, n)


def openlex3d_frequencies(
    triplet: PredictionTriplet,
    text_features: onp.ndarray,
    prompts: Sequence[str],
    gt: OpenLex3DGroundTruth,
    top_n: int = 5,
    voxel_size: float = 0.05,
    excluded_labels: Sequence[str] = DEFAULT_EXCLUDED_LABELS,
) -> FrequencyResult:
    """The whole OpenLex3D frequency evaluation of a prediction triplet.

    ``text_features`` are the prompts' text embeddings ``(L, D)`` in the space of
    ``triplet.embeddings`` (OpenLex3D uses OpenCLIP ViT-H-14 on the raw prompts).
    """
    points, feats = downsample_triplet(triplet, voxel_size)
    labels = top_n_labels(feats, text_features, prompts, top_n)
    return category_frequency_topn(points, labels, gt, excluded_labels)
