"""The synthetic world's ground truth in OpenLex3D's form (for :mod:`.openlex3d`).

OpenLex3D's ground truth is a labelled point cloud (every point carries an object
id) plus, per object, four label sets written by human annotators: *synonyms* (what
the object is), *depictions* (what is shown on it), *visually similar* (what it could
be mistaken for) and *clutter* (ids of neighbouring objects, whose labels count as the
``clutter`` category). The synthetic world (:mod:`lexisg_jax.synthetic`) has no
annotators; this module **simulates** the annotation from the class labels, the
room kinds and the geometry, with fixed documented tables:

* **synonyms** -- the class name (``"door_frame"`` -> ``"door frame"``), the class
  aliases of :data:`CLASS_SYNONYMS` (e.g. sofa: couch) and the context aliases of
  :data:`ROOM_SYNONYMS` (e.g. a table in a living room is also a "coffee table") and
  of the size rules in :func:`object_label_sets` (a cabinet at most 0.7 m high in a
  bedroom is a "nightstand", one at least 1.7 m high a "wardrobe").
* **depictions** -- empty for every object: the world's surfaces are procedural
  textures that depict nothing (no pictures, no screen content). The ``depictions``
  frequency of a synthetic scene is therefore 0 by construction.
* **visually similar** -- :data:`VISUALLY_SIMILAR`, per class (table ~ desk,
  cabinet ~ shelf / dresser, sofa ~ armchair, ...), minus any label that is already a
  synonym of the object.
* **clutter** -- the ids of the other *objects* (not floors, walls, ceilings, door
  frames) of the same room whose ground-truth points come within
  ``clutter_distance`` (default 0.15 m) of the object's points: chairs pushed to a table, a lamp beside a sofa.
  OpenLex3D's annotators list objects lying on or touching an object; contact
  distance in the sampled cloud is the stand-in.
* Structure (floor, wall, ceiling, door frame) is kept as objects whose synonyms are
  ``floor`` / ``wall`` / ``ceiling`` / ``doorframe``: OpenLex3D's default
  ``excluded_labels``, so their points are in the cloud but never counted, as in the
  benchmark.

The point cloud is an area-uniform sample of the world's exposed surfaces
(:meth:`~lexisg_jax.synthetic.world.World.sample_point_cloud`, a laser-scan stand-in)
with each point's instance id as its object id, or a dataset's ``gt_cloud.ply``.

The prompt list (OpenLex3D encodes "the dataset's prompt list": every label that
occurs in the ground truth) is :func:`synthetic_prompts`, raw labels with spaces.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as onp
from scipy.spatial import cKDTree

from ..errors import LexisgError, field_error
from ..synthetic.groundtruth import CLASS_NAMES, STRUCTURE_CLASSES, InstanceInfo
from .geometry import check_points
from .openlex3d import ObjectLabels, OpenLex3DGroundTruth

__all__ = [
    "CLASS_SYNONYMS",
    "CLUTTER_DISTANCE",
    "ROOM_SYNONYMS",
    "RawLabelSets",
    "VISUALLY_SIMILAR",
    "clutter_neighbours",
    "dataset_openlex3d_ground_truth",
    "object_label_sets",
    "synthetic_openlex3d_ground_truth",
    "synthetic_prompts",
    "world_openlex3d_ground_truth",
]

#: Class -> synonyms (raw labels; the first is the class name as a phrase).
CLASS_SYNONYMS: Dict[str, Tuple[str, ...]] = {
    "floor": ("floor",),
    "wall": ("wall",),
    "ceiling": ("ceiling",),
    "door_frame": ("door frame", "doorframe"),
    "table": ("table",),
    "chair": ("chair",),
    "bed": ("bed",),
    "sofa": ("sofa", "couch"),
    "cabinet": ("cabinet", "cupboard"),
    "shelf": ("shelf", "bookshelf", "bookcase"),
    "plant": ("plant", "potted plant", "houseplant"),
    "toilet": ("toilet",),
    "sink": ("sink", "washbasin"),
    "desk": ("desk",),
    "tv": ("tv", "television"),
    "lamp": ("lamp", "floor lamp"),
    "book": ("book", "books"),
    "cup": ("cup", "mug"),
    "box": ("box", "cardboard box"),
    "picture": ("picture", "painting", "poster", "picture frame"),
    "window": ("window",),
    "rug": ("rug", "carpet"),
}

#: (class, room kind) -> extra synonyms the room gives the object.
ROOM_SYNONYMS: Dict[Tuple[str, str], Tuple[str, ...]] = {
    ("table", "living_room"): ("coffee table",),
    ("table", "lounge"): ("coffee table",),
    ("table", "dining_room"): ("dining table",),
    ("table", "kitchen"): ("dining table", "kitchen table"),
    ("table", "kitchenette"): ("kitchen table",),
    ("table", "meeting_room"): ("conference table",),
    ("chair", "office"): ("office chair",),
    ("chair", "study"): ("office chair",),
    ("chair", "meeting_room"): ("office chair",),
    ("cabinet", "kitchen"): ("kitchen cabinet",),
    ("cabinet", "kitchenette"): ("kitchen cabinet",),
    ("sink", "kitchen"): ("kitchen sink",),
}

#: Class -> labels of things it could be mistaken for (simulated annotation).
VISUALLY_SIMILAR: Dict[str, Tuple[str, ...]] = {
    "table": ("desk", "counter"),
    "desk": ("table",),
    "chair": ("stool", "armchair"),
    "sofa": ("armchair", "bench"),
    "bed": ("sofa", "mattress"),
    "cabinet": ("shelf", "dresser"),
    "shelf": ("cabinet",),
    "plant": ("flowers", "vase"),
    "toilet": ("sink",),
    "sink": ("toilet", "bathtub"),
    "tv": ("monitor", "screen"),
    "lamp": ("light",),
}

#: Objects whose point sets come this close are each other's clutter (m).
CLUTTER_DISTANCE = 0.15

#: Size rules for cabinets in bedrooms (height of the box, m).
_NIGHTSTAND_MAX_HEIGHT = 0.7
_WARDROBE_MIN_HEIGHT = 1.7


@dataclasses.dataclass(frozen=True)
class RawLabelSets:
    """One object's label sets as phrases (with spaces), before OpenLex3D's stripping."""

    synonyms: Tuple[str, ...]
    depictions: Tuple[str, ...] = ()
    vis_sim: Tuple[str, ...] = ()

    def labels(self) -> Tuple[str, ...]:
        return self.synonyms + self.depictions + self.vis_sim


def _dedupe(items: Iterable[str]) -> Tuple[str, ...]:
    out: List[str] = []
    seen = set()
    for x in items:
        key = x.replace(" ", "")
        if key not in seen:
            seen.add(key)
            out.append(x)
    return tuple(out)


def object_label_sets(info: InstanceInfo, room_kind: Optional[str] = None) -> RawLabelSets:
    """The simulated annotation of one instance (see the module docstring).

    ``room_kind`` is the kind of the room the instance stands in (``None`` for door
    frames or when unknown: no context synonyms).
    """
    label = info.label
    if label not in CLASS_SYNONYMS:
        raise field_error("instances", info.id, f"label {label!r} has no synonym entry (classes: {CLASS_NAMES[1:]})")
    syn = list(CLASS_SYNONYMS[label])
    if room_kind is not None:
        syn += ROOM_SYNONYMS.get((label, room_kind), ())
        if label == "cabinet" and room_kind == "bedroom":
            height = float(info.box.extents[2])
            if height <= _NIGHTSTAND_MAX_HEIGHT:
                syn.append("nightstand")
            elif height >= _WARDROBE_MIN_HEIGHT:
                syn.append("wardrobe")
    synonyms = _dedupe(syn)
    keys = {s.replace(" ", "") for s in synonyms}
    vis = _dedupe(v for v in VISUALLY_SIMILAR.get(label, ()) if v.replace(" ", "") not in keys)
    return RawLabelSets(synonyms=synonyms, depictions=(), vis_sim=vis)


def clutter_neighbours(
    points: onp.ndarray,
    object_ids: onp.ndarray,
    candidates: Sequence[int],
    distance: float = CLUTTER_DISTANCE,
) -> Dict[int, Tuple[int, ...]]:
    """For each id in ``candidates``: the other candidates whose points come within
    ``distance`` of its points (symmetric; sorted ids; an id without points has none)."""
    if not distance >= 0:
        raise field_error("clutter_distance", None, f"{distance} must be >= 0")
    pts = onp.asarray(points, onp.float64)
    ids = onp.asarray(object_ids)
    trees = {}
    for c in candidates:
        sel = pts[ids == c]
        if sel.shape[0]:
            trees[int(c)] = (cKDTree(sel), sel)
    out: Dict[int, set] = {int(c): set() for c in candidates}
    keys = sorted(trees)
    for i, a in enumerate(keys):
        ta, pa = trees[a]
        lo_a, hi_a = pa.min(axis=0), pa.max(axis=0)
        for b in keys[i + 1 :]:
            tb, pb = trees[b]
            # Bounding boxes farther apart than `distance` cannot touch.
            gap = onp.maximum(onp.maximum(pb.min(axis=0) - hi_a, lo_a - pb.max(axis=0)), 0.0)
            if float(onp.linalg.norm(gap)) > distance:
                continue
            small, big = (pa, tb) if pa.shape[0] <= pb.shape[0] else (pb, ta)
            d, _ = big.query(small, k=1, distance_upper_bound=distance + 1e-12)
            if onp.isfinite(d).any():
                out[a].add(b)
                out[b].add(a)
    return {k: tuple(sorted(v)) for k, v in out.items()}


def synthetic_openlex3d_ground_truth(
    points: Any,
    instance_ids: Any,
    instances: Mapping[int, InstanceInfo],
    room_kinds: Optional[Mapping[int, str]] = None,
    clutter_distance: float = CLUTTER_DISTANCE,
) -> OpenLex3DGroundTruth:
    """OpenLex3D ground truth from a labelled synthetic cloud and its instance records.

    Parameters
    ----------
    points:
        ``(P, 3)`` ground-truth points (world frame).
    instance_ids:
        ``(P,)`` instance id of each point (0 = no instance: kept in the cloud, not
        evaluated); every other id must be a key of ``instances``.
    instances:
        instance id -> :class:`~lexisg_jax.synthetic.groundtruth.InstanceInfo`.
    room_kinds:
        room id -> room kind (for the context synonyms); ``None``: none.
    """
    pts = check_points(points, "points")
    ids = onp.asarray(instance_ids)
    if ids.shape != (pts.shape[0],) or not onp.issubdtype(ids.dtype, onp.integer):
        raise field_error("instance_ids", None, f"need {pts.shape[0]} integer ids, got shape {ids.shape} {ids.dtype}")
    ids = ids.astype(onp.int64)
    unknown = onp.flatnonzero((ids != 0) & ~onp.isin(ids, onp.asarray(sorted(instances), onp.int64)))
    if unknown.size:
        k = int(unknown[0])
        raise field_error("instance_ids", k, f"instance {int(ids[k])} is not in instances")
    kinds = dict(room_kinds or {})
    objects: Dict[int, ObjectLabels] = {}
    raw: Dict[int, RawLabelSets] = {}
    for iid, info in instances.items():
        raw[int(iid)] = object_label_sets(info, kinds.get(int(info.room_id)))
    clutter: Dict[int, Tuple[int, ...]] = {}
    by_room: Dict[int, List[int]] = {}
    for i, info in instances.items():
        if info.label not in STRUCTURE_CLASSES:
            by_room.setdefault(int(info.room_id), []).append(int(i))
    for members in by_room.values():
        clutter.update(clutter_neighbours(pts, ids, members, clutter_distance))
    for iid, r in raw.items():
        objects[iid] = ObjectLabels(
            synonyms=r.synonyms, depictions=r.depictions, vis_sim=r.vis_sim, clutter=clutter.get(iid, ())
        )
    return OpenLex3DGroundTruth(pts, ids, objects)


def synthetic_prompts(
    instances: Mapping[int, InstanceInfo], room_kinds: Optional[Mapping[int, str]] = None
) -> Tuple[str, ...]:
    """The prompt list: every raw label of every instance's label sets, sorted, once each
    (labels equal after removing spaces count once; the first spelling is kept)."""
    kinds = dict(room_kinds or {})
    labels: List[str] = []
    for info in instances.values():
        labels += object_label_sets(info, kinds.get(int(info.room_id))).labels()
    return tuple(sorted(_dedupe(sorted(labels))))


def world_openlex3d_ground_truth(
    world: Any,
    points_per_m2: float = 1000.0,
    seed: int = 0,
    clutter_distance: float = CLUTTER_DISTANCE,
) -> Tuple[OpenLex3DGroundTruth, Tuple[str, ...]]:
    """Ground truth and prompt list of a :class:`~lexisg_jax.synthetic.world.World`.

    The cloud samples the exposed surfaces at ``points_per_m2`` (default 1000, about
    3.2 cm mean spacing: inside OpenLex3D's 5 cm association radius).
    """
    if not points_per_m2 > 0:
        raise field_error("points_per_m2", None, f"{points_per_m2} must be positive")
    area = float(onp.asarray(world.mesh.area_faces)[onp.asarray(world.face_exposed)].sum())
    count = max(1, int(round(area * points_per_m2)))
    pts, inst, _, _ = world.sample_point_cloud(count, seed=seed)
    kinds = {int(r.id): str(r.kind) for r in world.plan.rooms}
    gt = synthetic_openlex3d_ground_truth(pts, inst, world.instances, kinds, clutter_distance)
    return gt, synthetic_prompts(world.instances, kinds)


def dataset_openlex3d_ground_truth(
    dataset: Any, clutter_distance: float = CLUTTER_DISTANCE
) -> Tuple[OpenLex3DGroundTruth, Tuple[str, ...]]:
    """Ground truth and prompt list of a ``lexisg-rgbd`` :class:`~lexisg_jax.io.dataset.Dataset`
    (its ``gt_cloud.ply`` and ``objects.json``; room kinds from ``rooms.json``)."""
    pts, inst, _, _ = dataset.point_cloud()
    kinds: Dict[int, str] = {}
    for k, r in enumerate(dataset.rooms.get("rooms", [])):
        try:
            kinds[int(r["id"])] = str(r["kind"])
        except (KeyError, TypeError, ValueError):
            raise field_error("rooms.json: rooms", k, "needs integer 'id' and string 'kind'") from None
    gt = synthetic_openlex3d_ground_truth(pts, inst, dataset.instances, kinds, clutter_distance)
    return gt, synthetic_prompts(dataset.instances, kinds)
