"""A synthetic multi-room world with full ground truth (numpy / trimesh / embreex; no torch).

Pipeline::

    world = make_world(WorldConfig(seed=0, plan=FloorPlanConfig(n_rooms=6)))
    walk = plan_walkthrough(world, WalkthroughConfig(n_frames=1500))
    seq = SyntheticSequence(world, walk, PinholeCamera.from_fov(320, 240, 90.0))
    seq.rgb(0), seq.depth(0), seq.instance(0), seq.frame_info(0)
    lexisg_jax.io.dataset.save_dataset("scene0", seq)   # the on-disk format

Modules
-------
:mod:`.floorplan`    seeded apartments/offices: rooms along corridors, doors, open plan
:mod:`.meshes`       walls with openings, floors, ceilings, door frames, furniture
:mod:`.decor`        pictures, posters, windows, rugs, clutter on tables and cabinets
:mod:`.textures`     procedural and photographic texture catalogue, mip-mapped atlas
:mod:`.materials`    room palettes, object materials, decor images, room lights
:mod:`.world`        assembles the labelled scene mesh, places furniture and decor
:mod:`.camera`       pinhole camera (OpenCV axes, integer pixel centres, z-depth, distortion)
:mod:`.render`       Embree ray-cast RGB / z-depth / instance / class renderer
:mod:`.lighting`     room lights, soft shadows, corner occlusion, exposure, vignetting, noise
:mod:`.walkthrough`  handheld-like room tours through doors with look-arounds and revisits
:mod:`.sequence`     lazily rendered sequence (optional motion blur) + door/corridor cues
:mod:`.groundtruth`  boxes, instance / frame records, the ``GroundTruthSource`` protocol

Conventions: world frame x east, y north, z up (floor at z = 0), metres, radians
inside (degrees only in configs where named); poses camera-to-world, OpenCV camera
axes. Everything is a pure function of the seeds and configs: the same seed gives the
same world and the same images, bit for bit.
"""

from .camera import PinholeCamera
from .floorplan import Connection, FloorPlan, FloorPlanConfig, Room, generate_floorplan
from .groundtruth import CLASS_NAMES, FrameInfo, GroundTruthSource, InstanceInfo, OrientedBox
from .render import Frame, Renderer, look_at
from .sequence import CueThresholds, SyntheticSequence, frame_cues
from .walkthrough import Passage, Walkthrough, WalkthroughConfig, plan_walkthrough
from .world import World, WorldConfig, make_world

__all__ = [
    "CLASS_NAMES",
    "Connection",
    "CueThresholds",
    "FloorPlan",
    "FloorPlanConfig",
    "Frame",
    "FrameInfo",
    "GroundTruthSource",
    "InstanceInfo",
    "OrientedBox",
    "Passage",
    "PinholeCamera",
    "Renderer",
    "Room",
    "SyntheticSequence",
    "Walkthrough",
    "WalkthroughConfig",
    "World",
    "WorldConfig",
    "frame_cues",
    "generate_floorplan",
    "look_at",
    "make_world",
    "plan_walkthrough",
]
