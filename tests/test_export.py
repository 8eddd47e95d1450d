"""Outputs of a map: its records read off the scene graph, scene-graph save/load, Spark-DSG,
PLY, TUM and OpenLex3D round trips.

The map comes from the fake world (tests/test_mapper_fakes.py): rooms visited as
0, 1, 2, 1, 3 (one loop-closure merge) with room 3's reconstruction raising, so the
outputs carry live, merged and failed rooms, objects and both edge kinds.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as onp
import pytest
from jax import numpy as jnp
import trimesh

from lexisg_jax.errors import LexisgError
from lexisg_jax.export import export_all, load_map, openlex3d_triplet, save_map
from lexisg_jax.graph import EdgeKind
from lexisg_jax.io.trajectory import read_tum
from lexisg_jax.mapper.evaluation import score_map
from lexisg_jax.metrics.geometry import RoomBoxes
from lexisg_jax.mapper.map_state import output_scene
from lexisg_jax.metrics.openlex3d import load_triplet
from lexisg_jax.rooms.gravity import quat_wxyz_to_matrix
from lexisg_jax.rooms.open_plan import map_areas
from lexisg_jax.scene_graph import FailureReason, validate_scene_graph
from lexisg_jax.viz import plot_top_down

from test_mapper_fakes import FailingReconstructor, FakeReconstructor, FakeWorld, run_fake


@pytest.fixture(scope="module")
def result():
    world = FakeWorld(visits=(0, 1, 2, 1, 3), frames_per_room=40)
    rec = FailingReconstructor(FakeReconstructor(world, scale_std=0.1, drift_deg_per_m=0.5), raise_on=180)
    res = run_fake(world, reconstructor=rec)
    assert res.failed_rooms() and any(r.merged_from for r in res.rooms)
    assert sum(r.objects.count for r in res.live_rooms()) >= 2
    return res


def _leaves(obj, prefix=""):
    """Every array / scalar of a MapResult, keyed by path."""
    out = {}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            out.update(_leaves(getattr(obj, f.name), f"{prefix}.{f.name}"))
    elif hasattr(obj, "wxyz_xyz_logs"):
        out[prefix] = obj.wxyz_xyz_logs
    elif hasattr(obj, "__jax_dataclass__") or type(obj).__name__ in ("RoomPoseGraph", "RoomEdges"):
        for name in obj.__dataclass_fields__:
            out.update(_leaves(getattr(obj, name), f"{prefix}.{name}"))
    elif isinstance(obj, dict):
        for k, v in obj.items():
            out.update(_leaves(v, f"{prefix}[{k!r}]"))
    elif isinstance(obj, (list, tuple)):
        for k, v in enumerate(obj):
            out.update(_leaves(v, f"{prefix}[{k}]"))
    else:
        out[prefix] = obj
    return out


def test_scene_graph_save_load_gives_identical_arrays(result, tmp_path):
    save_map(result, tmp_path / "sg")
    back = load_map(tmp_path / "sg")
    assert back.saved_up is not None and onp.array_equal(back.up, result.up)  # the up vector is recorded
    want = _leaves(dataclasses.replace(result, saved_up=result.up,
                                       frames=[dataclasses.replace(r, images=None) for r in result.frames]))
    got = _leaves(back)
    assert set(want) == set(got)
    arrays = 0
    for key, value in want.items():
        if hasattr(value, "shape") and hasattr(value, "dtype"):
            a, b = onp.asarray(value), onp.asarray(got[key])
            assert a.dtype == b.dtype and a.shape == b.shape, key
            assert onp.array_equal(a, b, equal_nan=a.dtype.kind == "f"), key
            arrays += 1
        else:
            assert value == got[key], key
    assert arrays > 50
    # The failure is recorded with its reason.
    assert [r.reason for r in back.failed_rooms()] == [r.reason for r in result.failed_rooms()]
    assert "RuntimeError" in back.failed_rooms()[0].reason


def test_load_map_errors_name_the_file(tmp_path):
    with pytest.raises(LexisgError, match="scene_graph.json"):
        load_map(tmp_path)
    save_map_dir = tmp_path / "bad"
    save_map_dir.mkdir()
    (save_map_dir / "scene_graph.json").write_text("{not json", encoding="utf-8")
    (save_map_dir / "scene_graph.npz").write_bytes(b"")
    with pytest.raises(LexisgError, match="not valid JSON"):
        load_map(save_map_dir)


def test_spark_dsg_export_loads_back_with_the_right_counts(result, tmp_path):
    spark_dsg = pytest.importorskip("spark_dsg")
    from lexisg_jax.export.spark import save_spark_dsg

    counts = save_spark_dsg(result, tmp_path / "dsg.json")
    g = spark_dsg.DynamicSceneGraph.load(str(tmp_path / "dsg.json"))
    live = result.live_rooms()
    n_obj = sum(r.objects.count for r in live)
    pairs = {tuple(sorted((e.a, e.b))) for e in result.live_edges()}
    assert g.get_layer(spark_dsg.DsgLayers.ROOMS).num_nodes() == len(live) == counts["rooms"]
    assert g.get_layer(spark_dsg.DsgLayers.OBJECTS).num_nodes() == n_obj == counts["objects"]
    assert g.get_layer(spark_dsg.DsgLayers.ROOMS).num_edges() == len(pairs) == counts["room_edges"]
    assert g.num_edges() == len(pairs) + n_obj
    # Object features and the room-object parent edges survive.
    room = next(r for r in live if r.objects.count)
    obj_nodes = list(g.get_layer(spark_dsg.DsgLayers.OBJECTS).nodes)
    feats = onp.stack([onp.asarray(n.attributes.semantic_feature).ravel() for n in obj_nodes])
    assert any(onp.allclose(f, room.objects.features[0]) for f in feats)
    for n in obj_nodes:
        assert g.has_edge(spark_dsg.NodeSymbol("R", n.attributes.metadata.get()["room_id"]).value, n.id.value)


def test_ply_tum_and_openlex3d_round_trip(result, tmp_path):
    written = export_all(result, tmp_path, spark=False)
    live = result.live_rooms()
    assert len(written["ply"]["rooms"]) == len(live)
    for room, path in zip(live, written["ply"]["rooms"]):
        cloud = trimesh.load(str(path), process=False)
        onp.testing.assert_allclose(onp.asarray(cloud.vertices), result.room_points_world(room), atol=1e-12)
    merged = trimesh.load(str(written["ply"]["map"][0]), process=False)
    assert len(merged.vertices) == sum(r.points.shape[0] for r in live)
    # TUM: the keyframes in the world frame after optimisation, scale dropped.
    traj = read_tum(written["trajectory"])
    ids, stamps, poses = result.keyframes()
    onp.testing.assert_allclose(traj.stamps, stamps, atol=1e-9)
    onp.testing.assert_allclose(traj.positions, poses[:, 4:7], atol=1e-9)
    q = onp.asarray(traj.poses.wxyz_xyz_logs)[:, :4]
    dots = onp.abs((q * poses[:, :4]).sum(axis=1))
    onp.testing.assert_allclose(dots, 1.0, atol=1e-9)
    # OpenLex3D triplet: one embedding per object, every point indexes its object.
    back = load_triplet(written["openlex3d"])
    want = openlex3d_triplet(result)
    onp.testing.assert_allclose(back.embeddings, want.embeddings, atol=1e-6)
    assert onp.array_equal(back.index, want.index)
    onp.testing.assert_allclose(back.points, want.points, atol=1e-9)
    assert back.embeddings.shape[0] == sum(r.objects.count for r in live)
    meta = json.loads((tmp_path / "scene_graph" / "scene_graph.json").read_text())
    assert [r["status"] for r in meta["rooms"]].count("failed") == len(result.failed_rooms())


def test_the_records_are_read_off_the_scene_graph(result):
    """The map's records come from its scene graph: poses, frame ranges, clouds, objects,
    failures, edges; the optimiser's graph is the scene graph without the failed nodes."""
    sg = validate_scene_graph(result.scene_graph)
    poses = onp.asarray(sg.rooms.poses.wxyz_xyz_logs)
    ra = sg.room_attrs
    live = result.live_rooms()
    assert len(live) == int((onp.asarray(sg.rooms.node_mask) & ~onp.asarray(ra.failed)).sum())
    for r in live:
        assert onp.array_equal(result.room_pose(r), poses[r.node])
        assert (int(ra.frame_start[r.node]), int(ra.frame_end[r.node])) == (r.segment[0], r.segment[1] + 1)
        off, cnt = int(ra.point_offset[r.node]), int(ra.point_count[r.node])
        assert onp.array_equal(r.points, onp.asarray(sg.room_points)[off: off + cnt]) and cnt == len(r.colors)
        obj = onp.flatnonzero(onp.asarray(sg.objects.mask) & (onp.asarray(sg.objects.room) == r.node))
        assert sorted(result.frames[r.id].object_slots.tolist()) == obj.tolist()
        assert r.objects.count == obj.size
        for k, slot in enumerate(result.frames[r.id].object_slots.tolist()):
            assert onp.array_equal(r.objects.poses[k], onp.asarray(sg.objects.pose.wxyz_xyz_logs)[slot])
            assert r.objects.labels[k] == result.labels.name_of(int(sg.objects.label[slot]))
    assert sum(r.objects.count for r in live) == int(onp.asarray(sg.objects.mask).sum()) >= 2
    # Failed rooms are failed nodes; merged rooms have no node.
    failed = onp.flatnonzero(onp.asarray(sg.rooms.node_mask) & onp.asarray(ra.failed))
    assert len(failed) == len(result.failed_rooms())
    assert (onp.asarray(ra.failure_reason)[failed] == FailureReason.RECONSTRUCTION).all()
    assert all(r.node == -1 and result.frames[r.id].node == -1 for r in result.rooms if r.merged_into >= 0)
    # Every live edge is a valid scene-graph edge between its rooms' nodes, with its measurement.
    e = sg.rooms.edges
    for rec, pairs in zip(result.edges, result.pairs):
        if rec.live:
            k = pairs.slot
            assert bool(e.valid[k]) and int(e.kind[k]) == rec.kind
            assert (int(e.i[k]), int(e.j[k])) == (result.rooms[rec.a].node, result.rooms[rec.b].node)
            assert onp.array_equal(rec.measured, onp.asarray(e.measured.wxyz_xyz_logs)[k])
    assert any(r.kind == EdgeKind.LOOP_CLOSURE for r in result.live_edges())
    # The optimiser's graph is the scene graph without the failed nodes and their leaf edges.
    g = result.graph
    assert int(onp.asarray(g.node_mask).sum()) == len(live)
    assert int(onp.asarray(g.edges.valid).sum()) == len(result.live_edges())


def test_open_plan_area_labels_sit_beside_the_room_cloud(result, tmp_path):
    # The fake rooms are not open-plan: no room carries labels; a labelled room keeps one per cloud row.
    assert all(r.areas is None for r in result.rooms)
    room = result.frames[result.live_rooms()[0].id]
    n = int(result.scene_graph.room_attrs.point_count[room.node])
    labelled = dataclasses.replace(result, frames=[dataclasses.replace(f, areas=onp.arange(n) % 2)
                                                   if f.id == room.id else f for f in result.frames])
    rec = labelled.rooms[room.id]
    assert rec.areas.shape == (rec.points.shape[0],) == (len(rec.colors),)
    back = load_map(save_map(labelled, tmp_path / "sg"))  # saved beside the scene graph's cloud rows
    assert onp.array_equal(back.rooms[room.id].areas, rec.areas)
    assert onp.array_equal(back.rooms[room.id].points, rec.points)


@pytest.fixture(scope="module")
def split(result):
    """The map with its largest live room divided in two open-plan areas (the halves of its
    world x), as the mapper gives a split room out: its cloud rows ordered by area, the
    labels in its frame store, each further area a node (``output_scene``)."""
    room = max(result.live_rooms(), key=lambda r: r.points.shape[0])
    x = result.room_points_world(room)[:, 0]
    lab = (x > onp.median(x)).astype(onp.int32)
    order = onp.argsort(lab, kind="stable")
    sg = result.scene_graph
    off, cnt = int(sg.room_attrs.point_offset[room.node]), int(sg.room_attrs.point_count[room.node])
    pts = onp.array(sg.room_points)
    pts[off: off + cnt] = pts[off: off + cnt][order]
    sg = dataclasses.replace(sg, room_points=pts if isinstance(sg.room_points, onp.ndarray) else jnp.asarray(pts))
    frames = [dataclasses.replace(f, colors=f.colors[order], areas=lab[order]) if f.id == room.id else f
              for f in result.frames]
    res = dataclasses.replace(result, scene_graph=output_scene(sg, frames, result.config.gap_sigma), frames=frames)
    return res, room, order


def test_open_plan_areas_are_rooms_of_the_scene_graph_exports_and_picture(result, split, tmp_path):
    res, room, order = split
    new = res.rooms[room.id]
    sg = validate_scene_graph(res.scene_graph)
    live = onp.asarray(sg.rooms.node_mask)
    assert live.sum() == onp.asarray(result.scene_graph.rooms.node_mask).sum() + 1
    area_node = int(onp.flatnonzero(live & (onp.asarray(sg.room_attrs.area_of) == room.node))[0])
    assert int(sg.room_attrs.point_count[area_node]) == int(new.areas.sum())
    areas = map_areas(res)
    names = [a.name for a in areas]
    assert f"R{room.id}a" in names and f"R{room.id}b" in names and len(areas) == len(res.live_rooms()) + 1
    assert sum(a.objects.size for a in areas) == sum(r.objects.count for r in res.live_rooms())
    # The room as a whole is unchanged: its cloud (reordered), objects, keyframes.
    onp.testing.assert_allclose(res.room_points_world(new), result.room_points_world(room)[order], atol=1e-12)
    for k in range(room.objects.count):
        onp.testing.assert_allclose(res.object_points_world(new, k), result.object_points_world(room, k), atol=1e-12)
    onp.testing.assert_allclose(res.keyframes()[2], result.keyframes()[2], atol=1e-12)
    # The saved map keeps the areas.
    back = load_map(save_map(res, tmp_path / "sg"))
    assert onp.array_equal(back.rooms[room.id].areas, new.areas)
    assert [a.name for a in map_areas(back)] == names
    # Spark-DSG: one room node per area, joined by an open-plan-area edge.
    spark_dsg = pytest.importorskip("spark_dsg")
    from lexisg_jax.export.spark import save_spark_dsg

    counts = save_spark_dsg(res, tmp_path / "dsg.json")
    g = spark_dsg.DynamicSceneGraph.load(str(tmp_path / "dsg.json"))
    rooms = g.get_layer(spark_dsg.DsgLayers.ROOMS)
    assert rooms.num_nodes() == len(areas) == counts["rooms"]
    meta = {n.attributes.name: n.attributes.metadata.get() for n in rooms.nodes}
    assert meta[f"room_{room.id}b"]["area"] == 1 and meta[f"room_{room.id}a"]["areas"] == 2
    kinds = [e.info.metadata.get().get("kind") for e in rooms.edges]
    assert kinds.count("open_plan_area") == 1
    assert plot_top_down(res, tmp_path / "top.png").stat().st_size > 0


def test_score_map_scores_each_open_plan_area_as_a_room(result, split):
    res, room, _ = split
    ids, stamps, poses = result.keyframes()
    c2w = onp.tile(onp.eye(4), (len(ids), 1, 1))
    c2w[:, :3, :3] = quat_wxyz_to_matrix(poses[:, :4])
    c2w[:, :3, 3] = poses[:, 4:7]
    gt_points = result.merged_points_world()[0]
    # Ground truth (the map's own frame): the chosen room is two rooms, its x halves.
    boxes, mins, maxs = [], [], []
    p = result.room_points_world(room)
    mid = float(onp.median(p[:, 0]))
    for rid, (lo, hi) in ((-1, (p.min(0), onp.r_[mid, p.max(0)[1:]])), (-2, (onp.r_[mid, p.min(0)[1:]], p.max(0)))):
        boxes.append(rid), mins.append(lo - 1e-6), maxs.append(hi + 1e-6)
    for r in result.live_rooms():
        q = result.room_points_world(r)
        if r.id != room.id and q.shape[0]:
            boxes.append(r.id), mins.append(q.min(0)), maxs.append(q.max(0))
    gt = RoomBoxes.axis_aligned(boxes, onp.asarray(mins), onp.asarray(maxs))
    off = score_map(result, stamps, c2w, gt_points, gt)
    on = score_map(res, stamps, c2w, gt_points, gt)
    assert on.rooms_output == off.rooms_output + 1 == len(result.live_rooms()) + 1
    assert on.ate_rmse == pytest.approx(off.ate_rmse, abs=1e-9) and on.chamfer == pytest.approx(off.chamfer)
    assert on.room_precision > off.room_precision + 0.05
    assert on.hovsg_room_precision is not None and on.hovsg_room_precision > off.hovsg_room_precision
