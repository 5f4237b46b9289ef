"""How many pixels each task's targets span in each camera view at the start of an episode.

For every task and seed, the episode's station is built (no rendering) and every perception
geometry of a target is projected exactly into every camera (pinhole model of
`fvla_drake.systems.cameras.camera_info`, camera pose from `look_at` and the parent's pose at
t = 0): a box by its 8 corners, a cylinder by 32 points on each rim. A target's span in a view
is the larger side of its projected bounding box, clipped to the image (occlusion is not
modelled). With `--visible`, the span is measured on the rendered label images instead (the
cameras' `RgbdSensor` label output: a body's geometry is labelled with its body index, the dirt
markers with theirs): the larger side of the bounding box of the target's visible pixels, so
what hides it (the sand, the arm, the object itself) counts. Targets on the world body (the
shaft) share the table's label and keep the projection. Prints one row per task and target,
and JSON on the last line.

    python benchmarks/camera_framing.py --seeds 20 [--v1] [--pictures docs/images]

`--pictures DIR` also writes DIR/cameras_<task>.png: the first frame of every view of seed 0,
v1's cameras above, v2's below.
"""

from __future__ import annotations

import argparse
import json
import math

import fvla_drake  # noqa: F401  (first: pins numpy's CPU dispatch, fvla_drake.cpu_dispatch)
import numpy as np
from pydrake.geometry import Box, Cylinder, Role

from fvla_drake.config import StationConfig, task_cameras, v1_cameras
from fvla_drake.systems.cameras import camera_info, look_at
from fvla_drake.tasks import TASK_NAMES
from fvla_drake.tasks.runner import make_episode_sim

TARGETS = {
    "press_bottle": {"bottle": ("bottle_body_visual", "bottle_cap_visual"), "cap": ("bottle_cap_visual",)},
    "clean_vase": {"dirt_band": ("dirt_markers_",), "vase": ("vase_visual",)},
    "clean_board": {"markers": ("dirt_markers_",), "board": ("board_visual",)},
    "retrieve_plate": {"sand_box": ("sand_visual",)},     # the plate is buried: hidden by design
    "assemble_gears": {"gear": ("gear_disc",), "shaft": ("shaft_visual", "shaft_key_visual"),
                       "shaft_on_plate": ("shaft_visual", "gear_base_plate_visual")},
}
"""Per task: target name -> the perception geometries it is made of (name prefixes)."""


def shape_points(shape) -> np.ndarray:
    """Points on the shape's surface, in its frame G, that bound its projection."""
    if isinstance(shape, Box):
        h = np.array([shape.width(), shape.depth(), shape.height()]) / 2
        return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    if isinstance(shape, Cylinder):
        a = np.linspace(0, 2 * math.pi, 32, endpoint=False)
        r, l = shape.radius(), shape.length() / 2
        ring = np.column_stack([r * np.cos(a), r * np.sin(a)])
        return np.vstack([np.column_stack([ring, np.full(32, z)]) for z in (-l, l)])
    raise ValueError(f"no points for shape {type(shape).__name__}")


def spans(task: str, seed: int, cameras, visible: bool = False) -> dict:
    """{target: {camera: span px}} at t = 0 of `task`'s episode `seed`."""
    sim = make_episode_sim(task, seed, cameras=visible, station_config=StationConfig(cameras=list(cameras)))
    plant, sg = sim.station.plant, sim.station.scene_graph
    ctx = sim.simulator.get_context()
    q = sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(ctx))
    inspector = q.inspector()
    plant_ctx = plant.GetMyContextFromRoot(ctx)
    points = {name: [] for name in TARGETS[task]}
    labels = {name: set() for name in TARGETS[task]}
    for gid in inspector.GetAllGeometryIds(Role.kPerception):
        gname = inspector.GetName(gid).split("::")[-1]
        for target, prefixes in TARGETS[task].items():
            if any(gname.startswith(p) for p in prefixes):
                label = inspector.GetPerceptionProperties(gid).GetProperty("label", "id")
                labels[target].add(int(label))
                X_WG = q.GetPoseInWorld(gid)
                if X_WG.translation()[2] < -1.0:          # a wiped marker (none at t = 0)
                    continue
                points[target].append(shape_points(inspector.GetShape(gid)) @ X_WG.rotation().matrix().T + X_WG.translation())
    label_images = {}
    if visible:
        for c in cameras:
            sensor = sim.station.diagram.GetSubsystemByName(f"camera_{c.name}")
            label_images[c.name] = np.array(sensor.label_image_output_port().Eval(sensor.GetMyContextFromRoot(ctx)).data[:, :, 0])
    out = {}
    for target, pts in points.items():
        if not pts:
            raise ValueError(f"{task}: no perception geometry for target '{target}'")
        p_W = np.vstack(pts)
        out[target] = {}
        for c in cameras:
            if visible and 0 not in labels[target]:           # 0: the world body (the table's label)
                rows, cols = np.nonzero(np.isin(label_images[c.name], list(labels[target])))
                out[target][c.name] = float(max(np.ptp(cols) + 1, np.ptp(rows) + 1)) if len(rows) else 0.0
                continue
            X_WP = plant.EvalBodyPoseInWorld(plant_ctx, plant.GetBodyByName(c.parent)) if c.parent != "world" else None
            X_PC = look_at(np.array(c.X_PC_xyz), np.array(c.look_at), np.array(c.up))
            X_WC = X_PC if X_WP is None else X_WP @ X_PC
            p_C = (p_W - X_WC.translation()) @ X_WC.rotation().matrix()
            info = camera_info(c)
            if np.any(p_C[:, 2] <= 1e-3):
                out[target][c.name] = 0.0
                continue
            u = info.focal_x() * p_C[:, 0] / p_C[:, 2] + info.center_x()
            v = info.focal_y() * p_C[:, 1] / p_C[:, 2] + info.center_y()
            u0, u1 = np.clip([u.min(), u.max()], 0, c.width)
            v0, v1 = np.clip([v.min(), v.max()], 0, c.height)
            out[target][c.name] = float(max(u1 - u0, v1 - v0))
    return out


def first_frames(task: str, seed: int, cameras) -> np.ndarray:
    """The views' images at t = 0 side by side (H x sum W x 3 uint8)."""
    sim = make_episode_sim(task, seed, cameras=True, station_config=StationConfig(cameras=cameras))
    ctx = sim.simulator.get_context()
    images = []
    for c in cameras:
        sensor = sim.station.diagram.GetSubsystemByName(f"camera_{c.name}")
        images.append(np.array(sensor.color_image_output_port().Eval(sensor.GetMyContextFromRoot(ctx)).data[:, :, :3]))
    return np.concatenate(images, axis=1)


def write_pictures(folder, tasks) -> None:
    from pathlib import Path

    from PIL import Image
    Path(folder).mkdir(parents=True, exist_ok=True)
    for task in tasks:
        rows = [first_frames(task, 0, v1_cameras()), first_frames(task, 0, task_cameras(task))]
        Image.fromarray(np.concatenate(rows, axis=0)).save(Path(folder) / f"cameras_{task}.png", optimize=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--v1", action="store_true", help="the v1 cameras (every task)")
    ap.add_argument("--tasks", nargs="*", default=list(TASK_NAMES))
    ap.add_argument("--visible", action="store_true", help="measure on the rendered label images")
    ap.add_argument("--pictures", help="write the first frames of seed 0 as PNGs into this folder")
    args = ap.parse_args(argv)
    if args.pictures:
        write_pictures(args.pictures, args.tasks)
    result = {}
    for task in args.tasks:
        cameras = v1_cameras() if args.v1 else task_cameras(task)
        rows = [spans(task, s, cameras, args.visible) for s in range(args.seeds)]
        result[task] = {}
        for target in TARGETS[task]:
            per_cam = {c.name: [r[target][c.name] for r in rows] for c in cameras}
            stats = {n: {"min": round(min(v), 1), "median": round(float(np.median(v)), 1)} for n, v in per_cam.items()}
            second = [sorted((r[target][c.name] for c in cameras), reverse=True)[1] for r in rows]
            result[task][target] = {"views": stats, "second_best_min": round(min(second), 1),
                                    "second_best_median": round(float(np.median(second)), 1)}
            print(f"{task:15s} {target:15s} " + "  ".join(f"{n} {s['min']:5.1f}/{s['median']:5.1f}" for n, s in stats.items())
                  + f"  | 2nd-best view min {min(second):5.1f}", flush=True)
    print(json.dumps({"seeds": args.seeds, "cameras": "v1" if args.v1 else "v2", "measure": "label images" if args.visible else
                      "projection", "spans_px": result}))
    return result


if __name__ == "__main__":
    main()
