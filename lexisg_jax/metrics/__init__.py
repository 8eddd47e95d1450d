"""Evaluation metrics, each following the definition of the work it is compared with.

* :mod:`.ate` -- absolute trajectory error as evo computes it (association,
  Umeyama alignment none / SE(3) / Sim(3), statistics); differentiable core in JAX.
* :mod:`.chamfer` -- accuracy / completion / chamfer distance as VGGT-SLAM's
  ``chamfer_distance_RMSE`` (Sim(3) alignment, optional ICP, 0.5 m clip), per room.
* :mod:`.room_segmentation` -- room precision / recall, Hydra's and HOV-SG's variants.
* :mod:`.openlex3d` -- OpenLex3D's category frequencies (``category_frequency_topn``).
* :mod:`.geometry` -- voxel grids and ground-truth room boxes shared by the above.
"""

from .ate import AteResult, associate, ate, ate_from_files, ate_trajectories
from .chamfer import (
    ChamferResult,
    IcpSettings,
    chamfer_distance,
    chamfer_per_room,
    icp_point_to_point,
    register_reconstruction,
)
from .geometry import RoomBoxes, voxel_downsample
from .openlex3d import (
    ObjectLabels,
    OpenLex3DGroundTruth,
    PredictionTriplet,
    category_frequency_topn,
    load_triplet,
    openlex3d_frequencies,
    save_triplet,
)
from .room_segmentation import (
    GtRoomBev,
    PredictedRoom,
    hovsg_room_metrics,
    hydra_room_metrics,
    score_rooms_hydra,
)
from .synthetic_gt import dataset_openlex3d_ground_truth, synthetic_openlex3d_ground_truth, synthetic_prompts, world_openlex3d_ground_truth  # noqa: F401

__all__ = [
    "AteResult",
    "ChamferResult",
    "GtRoomBev",
    "IcpSettings",
    "ObjectLabels",
    "OpenLex3DGroundTruth",
    "PredictedRoom",
    "PredictionTriplet",
    "RoomBoxes",
    "associate",
    "ate",
    "ate_from_files",
    "ate_trajectories",
    "category_frequency_topn",
    "chamfer_distance",
    "chamfer_per_room",
    "hovsg_room_metrics",
    "hydra_room_metrics",
    "icp_point_to_point",
    "load_triplet",
    "openlex3d_frequencies",
    "register_reconstruction",
    "save_triplet",
    "score_rooms_hydra",
    "voxel_downsample",
]
