"""Write the small example pose graphs in ``examples/data/`` (run from the repository root).

    python examples/make_example_graphs.py

* ``rooms.g2o``: a 12-room SE(3) pose graph (g2o ``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT``)
  drawn by :func:`lexisg_jax.random_graphs.random_room_graph` (seed 7) with unit room
  scales, initialised by chaining the noisy transition edges (odometry drift);
* ``rooms_sim3.txt``: the same kind of walk as a Sim(3) graph (``LEXISG_SIM3_GRAPH``
  text), with per-room scales (monocular reconstructions) and perturbed initial poses.

Both are generated here from seeded random draws (no external data); try them with
``lexisg optimize examples/data/rooms.g2o --out rooms_opt.g2o``.
"""

from __future__ import annotations

from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax_dataclasses as jdc  # noqa: E402
import numpy as onp  # noqa: E402
from jax import numpy as jnp  # noqa: E402

from lexisg_jax.graph import RoomPoseGraph  # noqa: E402
from lexisg_jax.io.g2o import write_g2o  # noqa: E402
from lexisg_jax.io.sim3_text import write_sim3_graph  # noqa: E402
from lexisg_jax.random_graphs import perturb_poses, random_room_graph  # noqa: E402
from lexisg_jax.sim3 import Sim3  # noqa: E402

HERE = Path(__file__).resolve().parent / "data"


def _unit_scale(graph: RoomPoseGraph) -> RoomPoseGraph:
    """The graph with every pose and measurement at scale 1 (what g2o SE(3) can hold)."""
    poses = onp.array(graph.poses.wxyz_xyz_logs)
    meas = onp.array(graph.edges.measured.wxyz_xyz_logs)
    poses[..., 7] = 0.0
    meas[..., 7] = 0.0
    edges = jdc.replace(graph.edges, measured=Sim3(jnp.asarray(meas)))
    return jdc.replace(graph, poses=Sim3(jnp.asarray(poses)), edges=edges)


def main() -> None:
    HERE.mkdir(parents=True, exist_ok=True)
    se3 = random_room_graph(12, seed=7, room_log_scale_range=0.0, log_scale_noise=0.01,
                            rotation_noise=0.05, translation_noise=0.15)
    write_g2o(HERE / "rooms.g2o", _unit_scale(se3.graph))
    sim3 = random_room_graph(12, seed=8)
    write_sim3_graph(HERE / "rooms_sim3.txt", perturb_poses(sim3.graph, seed=8, max_rotation=0.3,
                                                            max_log_scale=0.3, translation_sigma=0.5))
    print(f"wrote {HERE / 'rooms.g2o'} and {HERE / 'rooms_sim3.txt'}")


if __name__ == "__main__":
    main()
