"""Appearance cues of the image front-end on rendered rooms (simulated frames)."""

from __future__ import annotations

import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.protocols import CueEncoder
from models.image.cues import AppearanceEncoder, room_descriptor, room_similarity, transition_scores


@pytest.fixture(scope="module")
def two_rooms():
    from lexisg_jax.synthetic import FloorPlanConfig, PinholeCamera, Renderer, WorldConfig, make_world

    world = make_world(WorldConfig(seed=2, plan=FloorPlanConfig(n_rooms=3)))
    cam = PinholeCamera.from_fov(96, 72, 70.0)
    renderer = Renderer(world)
    rooms = [r for r in world.plan.rooms if not r.is_corridor][:2]
    frames = []
    for room in rooms:
        for yaw in (0.0, 6.0, 12.0, 18.0):
            a = np.radians(yaw)
            fwd = np.array([np.cos(a), np.sin(a), 0.0])
            right = np.cross(fwd, [0, 0, 1.0])
            T = np.eye(4)
            T[:3, :3] = np.stack([right, [0, 0, -1.0], fwd], 1)  # OpenCV axes: x right, y down
            T[:3, 3] = [room.center[0], room.center[1], 1.4]
            frames.append(np.asarray(renderer.render(cam, T).rgb))
    return np.stack(frames)


def test_descriptors_separate_rooms_and_novelty_peaks_at_the_change(two_rooms):
    enc = AppearanceEncoder()
    assert isinstance(enc, CueEncoder)
    feats = np.asarray(enc.encode_images(two_rooms))
    assert feats.shape == (8, AppearanceEncoder.dim)
    assert np.allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-5)
    a, b = room_descriptor(feats[:4]), room_descriptor(feats[4:])
    within = min(float(room_similarity(room_descriptor(feats[:2]), room_descriptor(feats[2:4]))),
                 float(room_similarity(room_descriptor(feats[4:6]), room_descriptor(feats[6:]))))
    assert within > float(room_similarity(a, b))
    nov = np.asarray(transition_scores(feats, 3))
    assert nov[0] == 0.0 and np.all((nov >= 0) & (nov <= 1))
    assert nov[4] > max(nov[1:4].max(), nov[5:].max())


def test_pixel_descriptor_has_no_text_space():
    with pytest.raises(LexisgError, match="no text space"):
        AppearanceEncoder().encode_text(["doorway"])
