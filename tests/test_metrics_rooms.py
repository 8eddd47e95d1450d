"""Room precision/recall: Hydra's voxel overlaps and HOV-SG's BEV shares, by hand."""

from __future__ import annotations

import numpy as np
import pytest

from lexisg_jax.errors import LexisgError
from lexisg_jax.metrics.geometry import RoomBoxes
from lexisg_jax.metrics.room_segmentation import (
    GtRoomBev,
    PredictedRoom,
    hovsg_room_metrics,
    hovsg_share,
    hydra_room_metrics,
    score_rooms_hydra,
)


def _keys(xs) -> np.ndarray:
    """Voxel keys (x, 0, 0) for the given x indices."""
    xs = np.asarray(list(xs), dtype=np.int64)
    return np.column_stack([xs, np.zeros_like(xs), np.zeros_like(xs)])


# --- Hydra ---------------------------------------------------------------------------


def test_hydra_hand_computed():
    gt = {"A": _keys(range(0, 10)), "B": _keys(range(10, 16))}  # |A| = 10, |B| = 6
    est = {
        1: _keys(range(0, 8)),  # 8 of A
        2: _keys([8, 9, 10, 11, 12, 13, 14]),  # 2 of A, 5 of B
        3: _keys([100, 101]),  # overlaps nothing
    }
    r = score_rooms_hydra(gt, est)
    assert r.variant == "hydra"
    np.testing.assert_array_equal(r.overlaps, [[8, 2, 0], [0, 5, 0]])
    assert r.gt_sizes == (10, 6) and r.est_sizes == (8, 7, 2)
    assert r.recalls == pytest.approx((8 / 10, 5 / 6))
    assert r.precisions == pytest.approx((1.0, 5 / 7, 0.0))
    assert r.total_recall == pytest.approx((8 + 5) / 16)
    assert r.total_precision == pytest.approx((8 + 5 + 0) / 17)


def test_hydra_open_plan_drops_precision_not_recall():
    gt = {"A": _keys(range(0, 10)), "B": _keys(range(10, 16))}
    exact = score_rooms_hydra(gt, {1: _keys(range(0, 10)), 2: _keys(range(10, 16))})
    assert exact.total_precision == 1.0 and exact.total_recall == 1.0
    merged = score_rooms_hydra(gt, {1: _keys(range(0, 16))})
    assert merged.total_recall == 1.0  # each true room is inside the merged one
    assert merged.total_precision == pytest.approx(10 / 16)  # it matches A only
    assert merged.recalls == (1.0, 1.0) and merged.precisions == pytest.approx((10 / 16,))


def test_hydra_from_points_with_boxes_and_only_labeled():
    v = 0.1
    # Map voxels along x: 0..19 (centres 0.05 .. 1.95); rooms split at x = 1.2.
    centres = (np.arange(20) + 0.5) * v
    map_points = np.column_stack([centres, np.full(20, 0.05), np.full(20, 0.05)])
    rooms = RoomBoxes.axis_aligned(
        ["left", "right"], mins=[[0, 0, 0], [1.0, 0, 0]], maxs=[[1.2, 1, 1], [1.8, 1, 1]]
    )  # left: voxels 0..11; right: 12..17 (10, 11 are in both boxes: first wins); 18, 19: none
    est = {
        "r1": map_points[:14] + [0.01, 0.0, 0.0],  # voxels 0..13: 12 left, 2 right
        "r2": np.concatenate([map_points[14:], map_points[14:] + 0.001]),  # 14..19, duplicates
    }
    r = hydra_room_metrics(map_points, rooms, est, voxel_size=v)
    assert r.gt_sizes == (12, 6)
    assert r.est_sizes == (14, 4)  # 18, 19 dropped: outside every GT room
    np.testing.assert_array_equal(r.overlaps, [[12, 0], [2, 4]])
    assert r.total_recall == pytest.approx((12 + 4) / 18)
    assert r.total_precision == pytest.approx((12 + 4) / 18)
    all_voxels = hydra_room_metrics(map_points, rooms, est, voxel_size=v, only_labeled=False)
    assert all_voxels.est_sizes == (14, 6)
    assert all_voxels.total_precision == pytest.approx((12 + 4) / 20)


def test_hydra_rejects_non_integer_keys():
    with pytest.raises(LexisgError, match=r"gt_rooms\['A'\]: voxel keys"):
        score_rooms_hydra({"A": np.zeros((2, 3))}, {})


# --- HOV-SG ----------------------------------------------------------------------------


def _bev(x0: float, x1: float, y0: float, y1: float, z: float, step: float = 0.1) -> np.ndarray:
    """Grid points with ``step`` spacing (> 5 cm: each is its own 5 cm voxel)."""
    xs = np.arange(round((x1 - x0) / step)) * step + x0 + step / 2
    ys = np.arange(round((y1 - y0) / step)) * step + y0 + step / 2
    g = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    return np.column_stack([g, np.full(len(g), z)])


def _gt(room_id, x0, x1) -> GtRoomBev:
    return GtRoomBev(room_id, _bev(x0, x1, 0, 1, 0.0), 0.0, 2.5, 1.2)


def _pred(room_id, x0, x1, zero=0.0, height=2.5) -> PredictedRoom:
    pts = _bev(x0, x1, 0, 1, 0.0)
    # Points at several heights: the BEV projection flattens them.
    pts = np.concatenate([pts + [0, 0, 0.3], pts + [0, 0, 1.7]])
    return PredictedRoom(room_id, pts, zero, height)


def test_hovsg_perfect_split():
    r = hovsg_room_metrics([_gt("A", 0, 2), _gt("B", 2, 3)], [_pred(1, 0, 2), _pred(2, 2, 3)])
    assert r.variant == "hovsg"
    assert r.precision == 1.0 and r.recall == 1.0


def test_hovsg_open_plan_drops_precision_not_recall():
    # |A| = 200 points, |B| = 100 points; one predicted room covers both (300).
    r = hovsg_room_metrics([_gt("A", 0, 2), _gt("B", 2, 3)], [_pred(1, 0, 3)])
    np.testing.assert_allclose(r.share_over_pred, [[200 / 300, 100 / 300]])
    np.testing.assert_allclose(r.share_over_gt, [[1.0, 1.0]])
    assert r.precision == pytest.approx(2 / 3)
    assert r.recall == 1.0


def test_hovsg_hand_computed_partial_and_unweighted():
    # Pred 1 = left 1.5 m of A (150 pts); pred 2 = right 0.5 m of A + all of B (50 + 100).
    r = hovsg_room_metrics([_gt("A", 0, 2), _gt("B", 2, 3)], [_pred(1, 0, 1.5), _pred(2, 1.5, 3)])
    # share(GT -> pred): GT points with a pred point within 5 cm, over |pred|.
    np.testing.assert_allclose(r.share_over_pred, [[1.0, 0.0], [50 / 150, 1.0 * 100 / 150]])
    # share(pred -> GT): pred points near the GT room, over |GT|.
    np.testing.assert_allclose(r.share_over_gt, [[150 / 200, 0.0], [50 / 200, 1.0]])
    assert r.precision == pytest.approx((1.0 + 100 / 150) / 2)
    assert r.recall == pytest.approx((150 / 200 + 1.0) / 2)  # unweighted over GT rooms


def test_hovsg_height_and_floor_rules():
    gts = [_gt("A", 0, 2), _gt("B", 2, 3)]
    # Predicted room mid-height 3.5 is outside A's and B's (0, 2.5): scores nothing.
    upstairs = _pred(9, 0, 2, zero=2.5, height=2.0)
    r = hovsg_room_metrics(gts, [_pred(1, 0, 2), _pred(2, 2, 3), upstairs])
    assert r.precision == pytest.approx(2 / 3)  # the unmatched room counts as 0
    assert r.recall == 1.0
    # B's mean height 1.2 is in no floor: B is never scored (recall 0 for it).
    r = hovsg_room_metrics(gts, [_pred(1, 0, 2), _pred(2, 2, 3)], floors=[(-1.0, 1.0)])
    assert r.recall == 0.0
    r = hovsg_room_metrics(gts, [_pred(1, 0, 2), _pred(2, 2, 3)], floors=[(1.0, 3.0)])
    assert r.recall == 1.0


def test_hovsg_share_is_clipped_to_one():
    gt = GtRoomBev("A", _bev(0, 2, 0, 1, 0.0), 0.0, 2.5, 1.2)  # 0.1 m grid, 200 points
    sparse = _bev(0, 2, 0, 1, 0.0, step=0.2)  # 50 points
    assert hovsg_share(gt.bev_points, sparse, radius=0.15) == pytest.approx(200 / 50)
    r = hovsg_room_metrics([gt], [PredictedRoom(1, sparse, 0.0, 2.5)], radius=0.15)
    assert r.share_over_pred[0, 0] == 1.0 and r.precision == 1.0
    assert hovsg_share(np.zeros((0, 3)), sparse) == 0.0
    with pytest.raises(LexisgError, match="up_axis"):
        hovsg_room_metrics([gt], [PredictedRoom(1, sparse, 0.0, 2.5)], up_axis=3)
