"""Camera images do not depend on the renderer's draw order: no two perception faces are
coplanar (the visual gaps), and a frame rendered from geometries registered in another order is
the same bytes."""

import dataclasses

import numpy as np
import pytest
from pydrake.geometry import Box, Cylinder, Role

import fvla_drake.systems.cameras as cameras
from fvla_drake.config import StationConfig, task_cameras
from fvla_drake.tasks import TASK_NAMES
from fvla_drake.tasks.runner import make_episode_sim


def _faces(shape, X_WG):
    """The planar faces of a box or a cylinder in W: (unit normal, a point, polygon vertices)."""
    R, p = X_WG.rotation().matrix(), X_WG.translation()
    faces = []
    if isinstance(shape, Box):
        h = np.array([shape.width(), shape.depth(), shape.height()]) / 2
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            for sign in (-1, 1):
                corners = []
                for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    c = np.zeros(3)
                    c[axis], c[u], c[v] = sign * h[axis], su * h[u], sv * h[v]
                    corners.append(R @ c + p)
                faces.append((sign * R[:, axis], R @ (sign * h[axis] * np.eye(3)[axis]) + p, np.array(corners)))
    elif isinstance(shape, Cylinder):
        a = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        for sign in (-1, 1):
            ring = np.column_stack([shape.radius() * np.cos(a), shape.radius() * np.sin(a), np.full(32, sign * shape.length() / 2)])
            faces.append((sign * R[:, 2], R @ [0, 0, sign * shape.length() / 2] + p, ring @ R.T + p))
    return faces


def _overlap_2d(A, B, tol=1e-7) -> bool:
    """Convex polygons A, B (k x 2) overlap in area (separating axis test; touching is apart)."""
    for P in (A, B):
        for i in range(len(P)):
            e = P[(i + 1) % len(P)] - P[i]
            n = np.array([-e[1], e[0]])
            if np.linalg.norm(n) < 1e-12:
                continue
            a, b = A @ n / np.linalg.norm(n), B @ n / np.linalg.norm(n)
            if a.max() <= b.min() + tol or b.max() <= a.min() + tol:
                return False
    return True


def coplanar_pairs(sim, tol=1e-7) -> list[tuple[str, str]]:
    """Pairs of perception geometries with coplanar, overlapping planar faces at t = 0."""
    sg = sim.station.scene_graph
    q = sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(sim.simulator.get_context()))
    inspector = q.inspector()
    geoms = []
    for g in inspector.GetAllGeometryIds(Role.kPerception):
        faces = _faces(inspector.GetShape(g), q.GetPoseInWorld(g))
        if faces:
            geoms.append((inspector.GetName(g), faces))
    pairs = []
    for i in range(len(geoms)):
        for j in range(i + 1, len(geoms)):
            hit = False
            for n1, p1, P1 in geoms[i][1]:
                for n2, p2, P2 in geoms[j][1]:
                    if abs(abs(n1 @ n2) - 1) > 1e-9 or abs(n1 @ (p2 - p1)) > tol:
                        continue
                    u = np.cross(n1, [1.0, 0, 0] if abs(n1[0]) < 0.9 else [0, 1.0, 0])
                    u /= np.linalg.norm(u)
                    v = np.cross(n1, u)
                    if _overlap_2d(np.column_stack([P1 @ u, P1 @ v]), np.column_stack([P2 @ u, P2 @ v])):
                        hit = True
                        break
                if hit:
                    break
            if hit:
                pairs.append((geoms[i][0], geoms[j][0]))
    return pairs


ROBOT = "rizon4s_ag95::"


@pytest.mark.parametrize("task", TASK_NAMES)
def test_no_two_perception_faces_are_coplanar(task):
    """Every pair but the robot model's own (fvla_drake/assets: pieces of one link)."""
    for seed in (0, 1):
        sim = make_episode_sim(task, seed, station_config=StationConfig(cameras=[]))
        pairs = [p for p in coplanar_pairs(sim) if not (p[0].startswith(ROBOT) and p[1].startswith(ROBOT))]
        assert pairs == [], f"{task} seed {seed}: coplanar perception faces"


SIZE_PX = 384
"""The test renders the task's cameras at 4x their resolution: a tie covers more pixels."""


def _first_frames(task, seed, reversed_copy, monkeypatch):
    monkeypatch.setattr(cameras, "REVERSED_COPY", reversed_copy)
    cams = [dataclasses.replace(c, width=SIZE_PX, height=SIZE_PX) for c in task_cameras(task)]
    sim = make_episode_sim(task, seed, cameras=True, station_config=StationConfig(cameras=cams))
    ctx = sim.simulator.get_context()
    out = {}
    for name in sim.station.camera_names:
        sensor = sim.station.diagram.GetSubsystemByName(f"camera_{name}")
        out[name] = np.array(sensor.color_image_output_port().Eval(sensor.GetMyContextFromRoot(ctx)).data, copy=True)
    return out


@pytest.mark.parametrize("task", TASK_NAMES)
def test_a_frame_is_the_same_bytes_whatever_the_registration_order(task, monkeypatch):
    """The render SceneGraph registered forwards and backwards (other geometry ids, the reverse
    draw order), and a rebuild in the same process: the same images."""
    a = _first_frames(task, 0, False, monkeypatch)
    b = _first_frames(task, 0, True, monkeypatch)
    c = _first_frames(task, 0, False, monkeypatch)
    for name in a:
        assert a[name].std() > 5.0, f"{task} {name}: a flat image"
        np.testing.assert_array_equal(a[name], b[name], err_msg=f"{task} {name}: registration order shows")
        np.testing.assert_array_equal(a[name], c[name], err_msg=f"{task} {name}: a rebuild differs")


_RENDER_SCRIPT = """
import dataclasses, sys
import numpy as np
from fvla_drake.config import StationConfig, task_cameras
from fvla_drake.tasks.runner import make_episode_sim
task, size, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
cams = [dataclasses.replace(c, width=size, height=size) for c in task_cameras(task)]
sim = make_episode_sim(task, 0, cameras=True, station_config=StationConfig(cameras=cams))
ctx = sim.simulator.get_context()
images = {}
for name in sim.station.camera_names:
    sensor = sim.station.diagram.GetSubsystemByName(f"camera_{name}")
    images[name] = np.array(sensor.color_image_output_port().Eval(sensor.GetMyContextFromRoot(ctx)).data)
import os
images["lp_num_threads"] = np.array(os.environ["LP_NUM_THREADS"])
np.savez(out, **images)
"""


def _render_in_process(task, size, tmp_path, lp_threads):
    import os
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    if lp_threads is not None:
        env["LP_NUM_THREADS"] = lp_threads
    out = tmp_path / f"{task}_{lp_threads}.npz"
    subprocess.run([sys.executable, "-c", _RENDER_SCRIPT, task, str(size), str(out)], env=env, check=True,
                   capture_output=True, timeout=300)
    return dict(np.load(out))


@pytest.mark.parametrize("task", ["clean_board", "assemble_gears"])
def test_a_frame_is_the_same_bytes_whatever_the_rasterizer_threads(task, tmp_path):
    """The renderer's default of one llvmpipe thread (cameras.RASTERIZER_THREADS, set when the
    environment does not choose) gives the same images as four threads, at SIZE_PX (many tiles)."""
    one = _render_in_process(task, SIZE_PX, tmp_path, None)
    four = _render_in_process(task, SIZE_PX, tmp_path, "4")
    assert str(one.pop("lp_num_threads")) == cameras.RASTERIZER_THREADS
    assert str(four.pop("lp_num_threads")) == "4"          # an explicit choice is kept
    for name in one:
        assert one[name].std() > 5.0, f"{task} {name}: a flat image"
        np.testing.assert_array_equal(one[name], four[name], err_msg=f"{task} {name}: the thread count shows")
