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
import trimesh

from lexisg_jax.errors import LexisgError
from lexisg_jax.export import export_all, load_map, openlex3d_triplet, save_map
from lexisg_jax.graph import EdgeKind
from lexisg_jax.io.trajectory import read_tum
from lexisg_jax.metrics.openlex3d import load_triplet
from lexisg_jax.scene_graph import FailureReason, validate_scene_graph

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
