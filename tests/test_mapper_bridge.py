"""A failed room: the bridge over it says what is known, the map shows the failure.

Unit checks of :mod:`lexisg_jax.mapper.bridge` and, through the mapper on the fake
world (``tests/test_mapper_fakes.py``, slow-marked: tens of seconds each on 2 cores), a
failed room with and without usable pairs across it: the edge, the map's components,
the scene graph's failed node, the picture. The default run checks the same through
the mapper in ``tests/test_mapper_streaming.py``.
"""

from __future__ import annotations

import dataclasses

import numpy as onp
import pytest
from jax import numpy as jnp

from lexisg_jax.graph import EdgeKind
from lexisg_jax.mapper.bridge import (
    PRIOR_NOTE,
    map_components,
    motion_prior,
    motion_rates,
    release_scale,
    unit_ratio_sigma,
)
from lexisg_jax.mapper.map_state import failed_room_poses
from lexisg_jax.mapper.state import EdgeRecord
from lexisg_jax.protocols import PairEstimate
from lexisg_jax.scene_graph import FailureReason, validate_scene_graph
from lexisg_jax.sim3 import Sim3

from test_mapper_fakes import FailingReconstructor, FakeReconstructor, FakeWorld, frame_of, run_fake


def _line_poses(n: int, step: float, turn: float = 0.0) -> onp.ndarray:
    """Cameras moving ``step`` along x per frame, turning ``turn`` rad per frame about z."""
    out = onp.zeros((n, 8))
    for k in range(n):
        out[k, :4] = [onp.cos(k * turn / 2), 0.0, 0.0, onp.sin(k * turn / 2)]
        out[k, 4] = k * step
    return out


def test_motion_rates_are_path_and_turn_per_frame():
    ids = onp.arange(0, 20, 2)  # keyframes every second frame
    speed, rate = motion_rates(ids, _line_poses(10, 0.3, 0.05))
    assert speed == pytest.approx(0.15)
    assert rate == pytest.approx(0.025)
    assert motion_rates(ids[:1], _line_poses(1, 0.3)) is None


def test_motion_prior_places_the_next_anchor_at_the_last_camera_with_sigma_from_the_gap():
    ids_a, poses_a = onp.arange(10), _line_poses(10, 0.1, 0.01)
    ids_b, poses_b = onp.arange(40, 50), _line_poses(10, 0.1)
    measured, info, note = motion_prior(ids_a, poses_a, ids_b, poses_b, 0.2, 10.0)
    # Z_ab = (last camera of a) @ (first camera of b)^-1; b's first camera is the identity.
    onp.testing.assert_allclose(measured, poses_a[-1], atol=1e-6)
    sigma = 1.0 / onp.diag(info)
    assert sigma[:3] == pytest.approx([0.1 * 31] * 3)  # 31 frames from 9 to 40
    assert sigma[3:6] == pytest.approx([0.01 * 31] * 3)
    assert sigma[6] == pytest.approx(0.2)
    assert note.startswith(PRIOR_NOTE)
    # A longer gap is less certain; no motion at all falls back (rotation at most pi).
    _, info_long, _ = motion_prior(ids_a, poses_a, ids_b + 100, poses_b, 0.2, 10.0)
    assert (onp.diag(info_long)[:6] < onp.diag(info)[:6]).all()
    still = onp.tile(_line_poses(1, 0.0), (2, 1))
    _, info_still, _ = motion_prior(onp.arange(2), still, onp.array([9]), still[:1], 0.2, 10.0)
    assert 1.0 / onp.diag(info_still)[0] == pytest.approx(1e-3)
    _, info_none, _ = motion_prior(onp.array([0]), still[:1], onp.array([9]), still[:1], 0.2, 10.0)
    assert 1.0 / onp.diag(info_none)[0] == pytest.approx(10.0)
    assert 1.0 / onp.diag(info_none)[3] == pytest.approx(onp.pi)


def test_release_scale_keeps_the_other_axes_and_sets_the_scale_variance():
    rng = onp.random.default_rng(0)
    a = rng.normal(size=(7, 7))
    info = a @ a.T + 7 * onp.eye(7)
    s = onp.linalg.cholesky(info).T
    out = release_scale(s, 0.5)
    cov_in, cov_out = onp.linalg.inv(s.T @ s), onp.linalg.inv(out.T @ out)
    onp.testing.assert_allclose(cov_out[:6, :6], cov_in[:6, :6], rtol=1e-9, atol=1e-12)
    onp.testing.assert_allclose(cov_out[6], [0, 0, 0, 0, 0, 0, 0.25], atol=1e-12)


def test_unit_ratio_sigma_is_the_spread_of_two_steps():
    assert unit_ratio_sigma([0.1]) == pytest.approx(onp.log(2.0))
    r = [0.0, 0.2, -0.2, 0.1]
    assert unit_ratio_sigma(r) == pytest.approx(onp.sqrt(2.0) * onp.std(r, ddof=1))
    assert unit_ratio_sigma([0.0, 0.0, 0.0]) == pytest.approx(0.05)


def _edge(a: int, b: int, note: str = "", live: bool = True) -> EdgeRecord:
    z = onp.zeros(0)
    return EdgeRecord(a, b, EdgeKind.TRANSITION, onp.zeros(8), onp.eye(7), z, z, onp.zeros((0, 8)), z,
                      note=note, live=live)


def test_map_components_split_at_motion_prior_bridges_and_join_at_other_edges():
    edges = [_edge(0, 2, PRIOR_NOTE + ": 30 frames"), _edge(2, 3), _edge(3, 5, PRIOR_NOTE), _edge(5, 6)]
    assert map_components([0, 2, 3, 5, 6], edges) == [[0], [2, 3], [5, 6]]
    joined = edges + [_edge(6, 0)]  # a loop closure back to the first room
    assert map_components([0, 2, 3, 5, 6], joined) == [[0, 5, 6], [2, 3]]
    assert map_components([0, 2, 3, 5, 6], edges + [_edge(6, 0, live=False)]) == [[0], [2, 3], [5, 6]]


class _NoFarPairs:
    """The fake models, except that pairs more than ``far`` frames apart are invalid (no
    co-visibility): across a failed room no pair is usable."""

    def __init__(self, base, far: int) -> None:
        self.base, self.far = base, far

    def reconstruct(self, images, frame_ids):
        return self.base.reconstruct(images, frame_ids)

    def relative_pose(self, images_p, images_q) -> PairEstimate:
        est = self.base.relative_pose(images_p, images_q)
        ok = [abs(frame_of(a) - frame_of(b)) <= self.far for a, b in zip(onp.asarray(images_p), onp.asarray(images_q))]
        return PairEstimate(T_pq=est.T_pq, confidence=est.confidence, valid=jnp.asarray(ok))


def _room_of(record, world) -> int:
    return int(onp.bincount(world.room_ids[record.frame_ids]).argmax())


def _fail_room_one(world: FakeWorld, far: int | None):
    base = FailingReconstructor(FakeReconstructor(world), nan_on=60)
    return run_fake(world, reconstructor=base if far is None else _NoFarPairs(base, far))


@pytest.mark.slow
def test_a_failed_room_without_pairs_is_bridged_by_a_motion_prior_and_shown(tmp_path):
    world = FakeWorld(visits=(0, 1, 2, 3), frames_per_room=40)
    result = _fail_room_one(world, far=10)
    (failed,) = result.failed_rooms()
    assert _room_of(failed, world) == 1
    bridge = [e for e in result.live_edges() if e.note.startswith(PRIOR_NOTE)]
    assert [(e.a, e.b) for e in bridge] == [(0, 2)]
    # The next room's anchor sits where room 0's last camera was; the translation sigma
    # covers the true motion across the failed room (honest), unlike the old sigma of 10.
    sigma = 1.0 / onp.diag(bridge[0].sqrt_info)
    truth = float(onp.linalg.norm(world.poses[result.rooms[2].frame_ids[0], 4:7]
                                  - world.poses[result.rooms[0].frame_ids[-1], 4:7]))
    assert 0.5 * truth < sigma[0] < 3.0 * truth
    ids, _, poses = result.keyframes()
    first_b = int(onp.searchsorted(ids, result.rooms[2].frame_ids[0]))
    onp.testing.assert_allclose(poses[first_b, 4:7], poses[first_b - 1, 4:7], atol=0.5)
    # Two components: nothing measured links room 0 to rooms 2 and 3.
    assert result.components() == [[0], [2, 3]]
    # The scene graph holds the failed room as a failed node with its frame range.
    sg = validate_scene_graph(result.scene_graph)
    slots = onp.flatnonzero(onp.asarray(sg.rooms.node_mask) & onp.asarray(sg.room_attrs.failed))
    assert slots.size == 1
    k = int(slots[0])
    assert int(sg.room_attrs.failure_reason[k]) == FailureReason.RECONSTRUCTION
    assert (int(sg.room_attrs.frame_start[k]), int(sg.room_attrs.frame_end[k])) == (failed.segment[0],
                                                                                   failed.segment[1] + 1)
    assert int(sg.room_attrs.point_count[k]) == 0
    assert set(failed_room_poses(result)) == {failed.id}
    # The picture draws it.
    from lexisg_jax.viz import plot_top_down

    assert plot_top_down(result, tmp_path / "map.png").stat().st_size > 0


@pytest.mark.slow
def test_a_failed_room_with_pairs_across_it_leaves_only_the_unit_ratio_unobserved():
    world = FakeWorld(visits=(0, 1, 2, 3), frames_per_room=40)
    result = _fail_room_one(world, far=None)
    bridge = [e for e in result.live_edges() if e.note == "bridge over a failed room"]
    assert [(e.a, e.b) for e in bridge] == [(0, 2)]
    (e,) = bridge
    cov = onp.linalg.inv(e.sqrt_info.T @ e.sqrt_info)
    assert cov[6, 6] == pytest.approx(onp.log(2.0) ** 2)  # one measured ratio so far: the default
    assert cov[:6, :6].max() < 1e-2  # the pairs still fix translation and rotation
    assert result.components() == [[0, 2, 3]]
    # The failed node is a leaf: optimising the scene graph's rooms moves no live room.
    from lexisg_jax.optim import OptimizerConfig, optimize

    sg = result.scene_graph
    solved, _ = optimize(sg.rooms, OptimizerConfig())
    live = [r.node for r in result.live_rooms()]
    onp.testing.assert_allclose(onp.asarray(solved.poses.wxyz_xyz_logs)[live][:, 4:],
                                onp.asarray(Sim3(result.graph.poses.wxyz_xyz_logs).wxyz_xyz_logs)[live][:, 4:],
                                atol=1e-4)


class _NoPairs:
    """A pair model whose every pair fails (too little overlap)."""

    def relative_pose(self, images_p, images_q):
        m = images_p.shape[0]
        return PairEstimate(T_pq=Sim3(jnp.full((m, 8), jnp.nan)), confidence=jnp.zeros(m), valid=jnp.zeros(m, bool))


def test_consecutive_rooms_without_a_valid_pair_get_a_motion_prior_in_the_unit_ratio():
    import contextlib

    from lexisg_jax.mapper.config import MapperConfig
    from lexisg_jax.mapper.edge_estimation import EdgeEstimator
    from lexisg_jax.mapper.store import RoomFrames
    from lexisg_jax.rooms.transition_edges import EdgeFusionParams

    imgs = onp.zeros((10, 4, 4, 3), onp.uint8)
    poses_a = _line_poses(10, 0.1, 0.05)
    turn = Sim3(jnp.asarray([onp.cos(0.6), 0.0, 0.0, onp.sin(0.6), 0.3, 0.0, 0.0, 0.0]))
    poses_b = onp.asarray((turn @ Sim3(jnp.asarray(_line_poses(10, 0.05)))).wxyz_xyz_logs)
    depth = onp.full((4, 4), 2.0)
    a = RoomFrames(0, onp.arange(10), (0, 9), local_poses=poses_a, images=imgs, boundary_depth={12: depth})
    b = RoomFrames(1, onp.arange(12, 22), (12, 21), local_poses=poses_b, images=imgs,
                   boundary_depth={12: depth / 2})  # room b's units are half of a's
    off = EdgeEstimator(_NoPairs(), MapperConfig(), EdgeFusionParams(), contextlib.nullcontext)
    measured, _, pairs = off.estimate(a, b, False, [0.0, 0.1, -0.1])  # the default: the weak identity edge
    onp.testing.assert_allclose(measured, [1, 0, 0, 0, 0, 0, 0, onp.log(2.0)], atol=1e-12)
    est = EdgeEstimator(_NoPairs(), MapperConfig(weak_edge_prior=True), EdgeFusionParams(), contextlib.nullcontext)
    measured, info, pairs = est.estimate(a, b, False, [0.0, 0.1, -0.1])
    assert pairs.note.startswith("weak edge (no valid pair)") and not pairs.note.startswith(PRIOR_NOTE)
    z = Sim3(jnp.asarray(measured))
    # b's first camera, carried by Z_ab into room a, sits on a's last camera (units of a).
    cam = onp.asarray((z @ Sim3(jnp.asarray(poses_b[0]))).as_matrix())
    last = onp.asarray(Sim3(jnp.asarray(poses_a[-1])).as_matrix())
    onp.testing.assert_allclose(cam[:3, 3], last[:3, 3], atol=1e-6)
    onp.testing.assert_allclose(cam[:3, :3] / 2.0, last[:3, :3], atol=1e-6)  # ratio 2 of room units
    assert measured[7] == pytest.approx(onp.log(2.0))
    sigma = 1.0 / onp.diag(info)
    assert sigma[0] == pytest.approx(0.1 * 3)  # a's motion per frame times the 3-frame gap
    assert sigma[6] == pytest.approx(0.5 * unit_ratio_sigma([0.0, 0.1, -0.1]))
    # Without the shared frame the ratio is open: scale 1, the bridge's scale sigma.
    b.boundary_depth = {}
    measured, info, _ = est.estimate(a, b, False, [0.0, 0.1, -0.1])
    assert measured[7] == pytest.approx(0.0)
    assert 1.0 / info[6, 6] == pytest.approx(unit_ratio_sigma([0.0, 0.1, -0.1]))


class _TurnsNoPairs(_NoPairs):
    """No valid pair, but the turn of every consecutive pair: ``turn`` rad about z, except
    for images whose first pixel is 255 (then the pair is invalid)."""

    def __init__(self, turn: float, weight: float = 1.0) -> None:
        self.turn, self.weight, self.calls = turn, weight, []

    def relative_rotation(self, images_p, images_q):
        m = images_p.shape[0]
        self.calls.append(m)
        par = onp.zeros((m, 8))
        par[:, 0], par[:, 3] = onp.cos(self.turn / 2), onp.sin(self.turn / 2)
        valid = onp.asarray(images_q)[:, 0, 0, 0] != 255
        return PairEstimate(T_pq=Sim3(jnp.asarray(par)), confidence=jnp.full(m, self.weight), valid=jnp.asarray(valid))


def test_consecutive_rooms_without_a_valid_pair_get_the_turn_chained_across_their_unregistered_frames():
    import contextlib

    from lexisg_jax.mapper.config import MapperConfig
    from lexisg_jax.mapper.edge_estimation import EdgeEstimator
    from lexisg_jax.mapper.store import RoomFrames
    from lexisg_jax.protocols import TurnEstimator
    from lexisg_jax.rooms.transition_edges import EdgeFusionParams

    imgs = onp.zeros((10, 4, 4, 3), onp.uint8)
    poses_a = _line_poses(10, 0.1, 0.05)
    poses_b = _line_poses(10, 0.05, -0.1)
    # a's frames 10, 11 and b's frames 12, 13 did not register: 5 turns from frame 9 to 14
    a = RoomFrames(0, onp.arange(10), (0, 13), local_poses=poses_a, images=imgs,
                   gap_ids=onp.array([10, 11, 12]), gap_images=onp.zeros((3, 4, 4, 3), onp.uint8))
    b = RoomFrames(1, onp.arange(14, 24), (11, 23), local_poses=poses_b, images=imgs,
                   gap_ids=onp.array([11, 12, 13]), gap_images=onp.zeros((3, 4, 4, 3), onp.uint8))
    front = _TurnsNoPairs(0.3)
    assert isinstance(front, TurnEstimator) and not isinstance(_NoPairs(), TurnEstimator)
    cfg = MapperConfig(weak_edge_prior=True)
    est = EdgeEstimator(front, cfg, EdgeFusionParams(), contextlib.nullcontext)
    R, sigma, count = est.turn_across(a, b)
    assert count == 5 and front.calls == [5] and sigma == pytest.approx(cfg.turn_sigma * onp.sqrt(5.0))
    measured, info, pairs = est.estimate(a, b, False, [0.0, 0.1, -0.1])
    assert "rotation measured by 5 chained turns" in pairs.note
    cam = onp.asarray((Sim3(jnp.asarray(measured)) @ Sim3(jnp.asarray(poses_b[0]))).as_matrix())
    last = onp.asarray(Sim3(jnp.asarray(poses_a[-1])).as_matrix())
    rz = onp.array([[onp.cos(1.5), -onp.sin(1.5), 0], [onp.sin(1.5), onp.cos(1.5), 0], [0, 0, 1]])
    onp.testing.assert_allclose(cam[:3, :3], last[:3, :3] @ rz, atol=1e-6)  # b's first camera turned 1.5 rad
    onp.testing.assert_allclose(cam[:3, 3], last[:3, 3], atol=1e-6)  # where a's last one was
    onp.testing.assert_allclose(onp.diag(info)[3:6], 1.0 / (cfg.turn_sigma * onp.sqrt(5.0)))
    half = EdgeEstimator(_TurnsNoPairs(0.3, weight=0.5), cfg, EdgeFusionParams(), contextlib.nullcontext)
    assert half.turn_across(a, b)[1] == pytest.approx(2 * sigma)  # turns of weight 1/2: twice the sigma
    # one turn missing: the prior keeps its unmeasured rotation (b's camera as a's)
    b.gap_images[2, 0, 0, 0] = 255  # frame 13, only b has it
    assert est.turn_across(a, b) is None
    measured, info, pairs = est.estimate(a, b, False, [0.0, 0.1, -0.1])
    cam = onp.asarray((Sim3(jnp.asarray(measured)) @ Sim3(jnp.asarray(poses_b[0]))).as_matrix())
    onp.testing.assert_allclose(cam[:3, :3], last[:3, :3], atol=1e-6)
    assert "chained turns" not in pairs.note and onp.diag(info)[3] < 1.0 / (cfg.turn_sigma * onp.sqrt(5.0))


def _sim3_matrix(scale: float, yaw: float, t) -> onp.ndarray:
    m = onp.eye(4)
    c, s = onp.cos(yaw), onp.sin(yaw)
    m[:3, :3] = scale * onp.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = t
    return m


class _WindowFrontEnd(_NoPairs):
    """No valid pair; reconstructs a window from the true camera path ``cams`` (stream id
    -> camera-to-world matrix) in units ``scale`` per metre, with depth 3 m everywhere,
    leaving frames whose first pixel is 255 unregistered."""

    def __init__(self, cams: dict, scale: float) -> None:
        self.cams, self.scale, self.calls = cams, scale, []

    def reconstruct(self, images, frame_ids):
        from lexisg_jax.protocols import RoomReconstruction

        ids = onp.asarray(frame_ids).tolist()
        self.calls.append(ids)
        unreg = onp.asarray(images)[:, 0, 0, 0] == 255
        anchor = onp.linalg.inv(self.cams[ids[0]])
        poses = []
        for f, bad in zip(ids, unreg):
            m = anchor @ self.cams[f]
            m[:3, 3] *= self.scale
            poses.append(onp.full(8, onp.nan) if bad else onp.asarray(Sim3.from_matrix(jnp.asarray(m)).wxyz_xyz_logs))
        n, h, w = len(ids), 4, 4
        depth = onp.where(unreg[:, None, None], 0.0, 3.0 * self.scale) * onp.ones((n, h, w))
        return RoomReconstruction(
            frame_ids=jnp.asarray(ids), poses=Sim3(jnp.asarray(onp.stack(poses))), depth=jnp.asarray(depth),
            intrinsics=jnp.tile(jnp.eye(3), (n, 1, 1)), confidence=jnp.asarray(depth > 0, float),
            points=jnp.zeros((n, 3)), point_colors=jnp.zeros((n, 3)), point_frame=jnp.arange(n),
            point_confidence=jnp.ones(n))


def _window_rooms():
    """Rooms ``a`` (frames 0-9) and ``b`` (14-23) on one camera path, frames 10-13
    registered in neither; their true edge; the path."""
    from lexisg_jax.mapper.store import RoomFrames

    # One camera path through both rooms: 0.2 m forward and 0.1 rad left per frame.
    cams = {f: _sim3_matrix(1.0, 0.1 * f, [0.2 * f, 0.0, 0.0]) for f in range(24)}
    to_a = _sim3_matrix(2.0, 0.4, [1.0, -2.0, 0.5])  # world -> room a: 2 units per metre
    to_b = _sim3_matrix(0.5, -1.1, [0.3, 0.0, -1.0])  # world -> room b: half a unit per metre

    def room(rid, ids, to_room, units):
        poses = []
        for f in ids:
            m = to_room @ cams[int(f)]
            m[:3, :3] /= units  # a camera pose: a rotation, its centre in room units
            poses.append(onp.asarray(Sim3.from_matrix(jnp.asarray(m)).wxyz_xyz_logs))
        depth = {int(f): onp.full((4, 4), 3.0 * units) for f in list(ids[:3]) + list(ids[-3:])}
        return RoomFrames(rid, onp.asarray(ids), (int(ids[0]), int(ids[-1])), local_poses=onp.stack(poses),
                          images=onp.zeros((len(ids), 4, 4, 3), onp.uint8), boundary_depth=depth)

    a = room(0, onp.arange(0, 10), to_a, 2.0)
    b = room(1, onp.arange(14, 24), to_b, 0.5)
    a.gap_ids, a.gap_images = onp.array([10, 11, 12]), onp.zeros((3, 4, 4, 3), onp.uint8)
    b.gap_ids, b.gap_images = onp.array([11, 12, 13]), onp.zeros((3, 4, 4, 3), onp.uint8)
    truth = to_a @ onp.linalg.inv(to_b)  # Z_ab = T_a^-1 T_b with T_r the room-to-world pose
    return a, b, truth, cams


def test_consecutive_rooms_without_a_valid_pair_are_linked_by_a_reconstruction_of_their_boundary_window():
    import contextlib

    from lexisg_jax.mapper.config import MapperConfig
    from lexisg_jax.mapper.edge_estimation import EdgeEstimator
    from lexisg_jax.rooms.transition_edges import EdgeFusionParams

    a, b, truth, cams = _window_rooms()
    front = _WindowFrontEnd(cams, scale=3.0)
    cfg = MapperConfig(weak_edge_prior=True, boundary_window=True)
    est = EdgeEstimator(front, cfg, EdgeFusionParams(min_inliers=2), contextlib.nullcontext)
    measured, info, pairs = est.estimate(a, b, False, [0.0, 0.1, -0.1])
    assert front.calls == [list(range(7, 17))]  # a's 3 boundary frames, the gap, b's first 3
    assert pairs.note.startswith("boundary window of 10 frames (10 registered): 3 x 3 pairs")
    assert pairs.p_ids.size == 9 and set(pairs.p_ids.tolist()) == {7, 8, 9}
    onp.testing.assert_allclose(onp.asarray(Sim3(jnp.asarray(measured)).as_matrix()), truth, atol=1e-6)
    assert onp.all(onp.isfinite(info))
    # Without a depth ratio to room b (no valid depth), its units come from camera distances.
    depth_b = b.boundary_depth
    b.boundary_depth = {f: onp.zeros_like(d) for f, d in depth_b.items()}
    measured, _, pairs = est.estimate(a, b, False, [0.0])
    assert pairs.note.endswith("units by depth and camera distances"), pairs.note
    onp.testing.assert_allclose(onp.asarray(Sim3(jnp.asarray(measured)).as_matrix()), truth, atol=1e-6)
    b.boundary_depth = depth_b
    # The window's own anchor and units do not matter; its unregistered frames are skipped.
    front = _WindowFrontEnd(cams, scale=0.01)
    b.images[0, 0, 0, 0] = 255  # frame 14 does not register in the window
    measured, _, pairs = EdgeEstimator(front, cfg, EdgeFusionParams(min_inliers=2), contextlib.nullcontext
                                       ).estimate(a, b, False, [0.0])
    assert "(9 registered): 3 x 2 pairs" in pairs.note
    onp.testing.assert_allclose(onp.asarray(Sim3(jnp.asarray(measured)).as_matrix()), truth, atol=1e-6)
    # No registered frame of b in the window: the motion prior, as without the option.
    b.images[:3, 0, 0, 0] = 255
    _, _, pairs = EdgeEstimator(front, cfg, EdgeFusionParams(min_inliers=2), contextlib.nullcontext
                                ).estimate(a, b, False, [0.0])
    assert pairs.note.startswith("weak edge (no valid pair; boundary window of 10 frames registered 3 of room 0's "
                                 "and 0 of room 1's)"), pairs.note
    # Off by default: no window is reconstructed.
    front = _WindowFrontEnd(cams, scale=3.0)
    EdgeEstimator(front, MapperConfig(weak_edge_prior=True), EdgeFusionParams(), contextlib.nullcontext
                  ).estimate(a, b, False, [0.0])
    assert front.calls == []


class _WindowAndTurns(_WindowFrontEnd):
    """The boundary window as above, and every consecutive turn ``turn`` rad about z."""

    def __init__(self, cams: dict, turn: float) -> None:
        super().__init__(cams, scale=1.0)
        self.turns = _TurnsNoPairs(turn)

    def relative_rotation(self, images_p, images_q):
        return self.turns.relative_rotation(images_p, images_q)


def test_a_boundary_window_that_turns_away_from_the_chained_turns_is_refused():
    import contextlib

    from lexisg_jax.mapper.config import MapperConfig
    from lexisg_jax.mapper.edge_estimation import EdgeEstimator
    from lexisg_jax.rooms.transition_edges import EdgeFusionParams

    a, b, truth, cams = _window_rooms()
    cfg = MapperConfig(weak_edge_prior=True, boundary_window=True)
    # The true turn (0.1 rad per frame): the window agrees and is kept, saying by how much.
    est = EdgeEstimator(_WindowAndTurns(cams, 0.1), cfg, EdgeFusionParams(min_inliers=2), contextlib.nullcontext)
    measured, _, pairs = est.estimate(a, b, False, [0.0])
    assert pairs.note.endswith("0.0 deg from the chained turns"), pairs.note
    onp.testing.assert_allclose(onp.asarray(Sim3(jnp.asarray(measured)).as_matrix()), truth, atol=1e-6)
    # Turns of 0.3 rad: the chain says 1.5 rad where the window says 0.5: refused, and the
    # motion prior takes the chained rotation.
    est = EdgeEstimator(_WindowAndTurns(cams, 0.3), cfg, EdgeFusionParams(min_inliers=2), contextlib.nullcontext)
    measured, _, pairs = est.estimate(a, b, False, [0.0])
    assert "the boundary window turns 57 deg away from the chained turns" in pairs.note, pairs.note
    assert pairs.note.startswith("weak edge") and "rotation measured by 5 chained turns" in pairs.note
    # A tolerance above the disagreement keeps the window.
    loose = dataclasses.replace(cfg, boundary_window_turn_tolerance=1.1)
    est = EdgeEstimator(_WindowAndTurns(cams, 0.3), loose, EdgeFusionParams(min_inliers=2), contextlib.nullcontext)
    assert est.estimate(a, b, False, [0.0])[2].note.startswith("boundary window")


def test_centre_ratio_is_the_ratio_of_camera_distances_over_pairs_far_enough_apart():
    from lexisg_jax.mapper.edge_estimation import centre_ratio

    c = onp.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 2.0, 0], [1.001, 2.0, 0]])
    assert centre_ratio(c, c / 4.0, 0.5) == pytest.approx(4.0)
    # Distances under the threshold are left out; without any pair left, nothing.
    assert centre_ratio(c[2:], c[2:] / 4.0, 0.5) is None
    assert centre_ratio(c[:1], c[:1], 0.0) is None
    assert centre_ratio(c, onp.zeros_like(c), 0.0) is None  # the other reconstruction has no baseline
