"""An in-memory synthetic RGB-D sequence: world + walkthrough + camera, rendered lazily.

:class:`SyntheticSequence` satisfies
:class:`~lexisg_jax.synthetic.groundtruth.GroundTruthSource`, like the on-disk
:class:`~lexisg_jax.io.dataset.Dataset`, so the simulated front end and the tests
can use either. Frames are rendered on first access and kept in a small cache.

Transition-cue ground truth (:func:`frame_cues`): ``door_fraction`` is the share of
pixels that show a door frame or a surface of another room seen through a door (a
room joined to the camera's room only open-plan does not count: no doorway cue
there, the paper's failure mode); ``corridor_fraction`` is the share of pixels on a
corridor's surfaces. A cue is *in view* when its fraction reaches its threshold.

Optional motion blur: ``motion_blur = n`` averages ``n`` renders over the shutter
interval into each RGB frame (depth, instance and cues stay those of the frame's pose).
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass
from typing import Dict, Iterator, Optional

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import field_error
from .camera import PinholeCamera
from .groundtruth import FrameInfo, InstanceInfo, class_id
from .render import Frame, Renderer
from .walkthrough import Walkthrough
from .world import World

__all__ = ["CueThresholds", "SyntheticSequence", "frame_cues"]


@dataclass(frozen=True)
class CueThresholds:
    door: float = 0.05
    """``door_fraction`` at or above which a door is in view (5 % of the image)."""
    corridor: float = 0.3
    """``corridor_fraction`` at or above which a corridor is in view."""


def frame_cues(world: World, frame: Frame, camera_room: int, thresholds: CueThresholds = CueThresholds()) -> FrameInfo:
    """Door / corridor ground truth of one rendered frame seen from ``camera_room``."""
    plan = world.plan
    open_partners = {
        c.other(camera_room)
        for c in plan.connections
        if c.kind == "open" and camera_room in (c.room_a, c.room_b)
    }
    room = frame.room
    other = (room >= 0) & (room != camera_room)
    for p in open_partners:
        other &= room != p
    door = (frame.semantic == class_id("door_frame")) | other
    corridors = [r.id for r in plan.rooms if r.is_corridor]
    corridor = np.isin(room, corridors) if corridors else np.zeros_like(door)
    df, cf = float(door.mean()), float(corridor.mean())
    return FrameInfo(
        room_id=int(camera_room),
        door_fraction=df,
        corridor_fraction=cf,
        door_in_view=df >= thresholds.door,
        corridor_in_view=cf >= thresholds.corridor,
    )


class SyntheticSequence:
    """Rendered walkthrough of a world (frames rendered on demand, LRU-cached)."""

    def __init__(
        self,
        world: World,
        walkthrough: Walkthrough,
        camera: PinholeCamera,
        thresholds: CueThresholds = CueThresholds(),
        cache_size: int = 64,
        motion_blur: int = 1,
        shutter: float = 0.5,
    ) -> None:
        if int(motion_blur) < 1 or not 0.0 < shutter <= 1.0:
            raise field_error("motion_blur", None, f"{motion_blur} samples, shutter {shutter}: need >= 1 and (0, 1]")
        self.motion_blur = int(motion_blur)
        """Sub-frame samples averaged into each RGB frame (1: no motion blur)."""
        self.shutter = float(shutter)
        """Exposure time as a fraction of the frame interval (the samples span it, ending at the frame's pose)."""
        self.world = world
        self.walkthrough = walkthrough
        self.camera = camera
        self.thresholds = thresholds
        self.renderer = Renderer(world)
        self.poses_c2w = walkthrough.poses_c2w
        self.timestamps = walkthrough.timestamps
        self.instances: Dict[int, InstanceInfo] = world.instances
        self._cache: "OrderedDict[int, Frame]" = OrderedDict()
        self._cache_size = cache_size
        self._info: Dict[int, FrameInfo] = {}

    @property
    def num_frames(self) -> int:
        return self.walkthrough.num_frames

    def __len__(self) -> int:
        return self.num_frames

    def _check(self, index: int) -> int:
        i = int(index)
        if not 0 <= i < self.num_frames:
            raise field_error("frame", i, f"outside [0, {self.num_frames})")
        return i

    def frame(self, index: int) -> Frame:
        i = self._check(index)
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        f = self.renderer.render(self.camera, self.poses_c2w[i])
        if self.motion_blur > 1 and i > 0:
            f = dataclasses.replace(f, rgb=self._blurred(i, f.rgb))
        self._cache[i] = f
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        if i not in self._info:
            self._info[i] = frame_cues(self.world, f, int(self.walkthrough.room_ids[i]), self.thresholds)
        return f

    def _blurred(self, i: int, last: np.ndarray) -> np.ndarray:
        """Mean of ``motion_blur`` renders at poses interpolated (slerp / lerp) over
        the shutter interval between frames ``i - 1`` and ``i``."""
        a, b = self.poses_c2w[i - 1], self.poses_c2w[i]
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]])))
        acc = last.astype(np.float32)
        for t in np.linspace(1.0 - self.shutter, 1.0, self.motion_blur)[:-1]:
            T = np.eye(4)
            T[:3, :3] = slerp([t]).as_matrix()[0]
            T[:3, 3] = a[:3, 3] + t * (b[:3, 3] - a[:3, 3])
            acc += self.renderer.render(self.camera, T).rgb
        return np.clip(np.rint(acc / self.motion_blur), 0, 255).astype(np.uint8)

    def rgb(self, index: int) -> np.ndarray:
        return self.frame(index).rgb

    def depth(self, index: int) -> np.ndarray:
        return self.frame(index).depth

    def instance(self, index: int) -> np.ndarray:
        return self.frame(index).instance

    def frame_info(self, index: int) -> FrameInfo:
        i = self._check(index)
        if i not in self._info:
            self.frame(i)
        return self._info[i]

    def frames(self, start: int = 0, stop: Optional[int] = None) -> Iterator[Frame]:
        for i in range(start, self.num_frames if stop is None else stop):
            yield self.frame(i)
