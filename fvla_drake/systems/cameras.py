"""RGB cameras: Drake `RgbdSensor`s on a render-only SceneGraph, sampled at the camera rate.

The cameras do not render from the plant's SceneGraph. That one's poses are evaluated at every
physics step (contact), and SceneGraph moves every engine's copy of a dynamic geometry whenever
its poses are evaluated: with the renderer there, every VTK actor moved 1,000 times per simulated
second for 10 camera samples (docs/performance.md). Here a second SceneGraph holds a copy of every
perception geometry (shape, pose in its frame, perception properties, labels included) and
`RenderPoses` gives its frames their world poses, read from the plant's SceneGraph only when a
camera samples.
"""

from __future__ import annotations

import math
import os

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange, DepthRenderCamera, FramePoseVector,
                              GeometryFrame, GeometryInstance, MakeRenderEngineVtk, QueryObject,
                              RenderCameraCore, RenderEngineVtkParams, Role, SceneGraph)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ZeroOrderHold
from pydrake.systems.sensors import CameraInfo, ImageRgba8U, RgbdSensor

from fvla_drake.config import CameraConfig

RENDERER_NAME = "fvla_vtk"
VISUAL_GAP_M = 1e-4
"""The gap between perception faces that would otherwise be coplanar (an object on the table,
the board on its stand, the sand box's walls on its floor, ...): an exact depth tie is resolved
by the renderer's draw order, which follows geometry ids. Visual geometry only; the collision
geometry keeps the exact faces."""
RENDER_SCENE_GRAPH = "render_scene_graph"
"""The name of the cameras' SceneGraph in the diagram."""

RASTERIZER_THREADS = "1"
"""Mesa llvmpipe's rasterizer threads (`LP_NUM_THREADS`) for the VTK renderer, unless the
environment already sets it. llvmpipe starts one thread per core by default; a 96 px view is a
handful of 64 px tiles, so handing them to other threads costs more than it saves, and with one
episode per core (`--workers 2` on 2 cores) the extra threads only compete. The images are the
same bytes for any thread count (tests/test_render_order.py); the speed is in docs/performance.md."""

REVERSED_COPY = False
"""Copy the perception geometries into the render SceneGraph in reverse order (frames and, on
each frame, geometries). Only for the test that images do not depend on registration order."""


class RenderPoses(LeafSystem):
    """The world poses of the render SceneGraph's frames, read from the plant's SceneGraph.

    Ports:
        query_object (input, QueryObject of the plant's SceneGraph)
        geometry_pose (output, FramePoseVector of the render SceneGraph's frames)

    The output is computed only when something downstream evaluates it: the render SceneGraph's
    query port, which only the cameras read, behind their zero-order holds (once per sample).
    """

    def __init__(self, frame_map: list[tuple[object, object]]):
        super().__init__()
        self._frame_map = list(frame_map)              # [(plant SceneGraph FrameId, render FrameId)]
        self.DeclareAbstractInputPort("query_object", AbstractValue.Make(QueryObject()))
        self.DeclareAbstractOutputPort("geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self._calc)

    def _calc(self, context, value) -> None:
        query = self.get_input_port(0).Eval(context)
        poses = value.get_mutable_value()
        poses.clear()
        for source_frame, render_frame in self._frame_map:
            poses.set_value(render_frame, query.GetPoseInWorld(source_frame))


def add_render_scene_graph(builder: DiagramBuilder, scene_graph, extra_frames=()) -> tuple[SceneGraph, dict]:
    """A SceneGraph (with the VTK renderer) holding a copy of every perception geometry of
    `scene_graph` as it is now, its frames posed from `scene_graph` by a `RenderPoses`.

    Args:
        extra_frames: FrameIds of `scene_graph` to copy even without perception geometry (a
            camera's parent).

    Returns:
        (render SceneGraph, {FrameId in `scene_graph`: FrameId in the render SceneGraph}); the
        world frame maps to the render SceneGraph's world frame.
    """
    # Mesa reads it once, when the process makes its first GL context (a later render engine
    # keeps the first one's setting).
    os.environ.setdefault("LP_NUM_THREADS", RASTERIZER_THREADS)
    render = builder.AddNamedSystem(RENDER_SCENE_GRAPH, SceneGraph())
    render.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams()))
    source = render.RegisterSource("perception_copy")
    inspector = scene_graph.model_inspector()
    world = inspector.world_frame_id()
    # In the order of their names, not of their ids or of how the scene registered them.
    frames = sorted(inspector.GetAllFrameIds(), key=inspector.GetName)
    if REVERSED_COPY:
        frames = frames[::-1]
    frame_map = {world: render.world_frame_id()}
    extra = set(extra_frames)
    for f in frames:
        geometries = sorted(inspector.GetGeometries(f, Role.kPerception), key=inspector.GetName)
        if REVERSED_COPY:
            geometries = geometries[::-1]
        if f != world and (geometries or f in extra):
            frame_map[f] = render.RegisterFrame(source, GeometryFrame(inspector.GetName(f)))
        for g in geometries:
            instance = GeometryInstance(inspector.GetPoseInFrame(g), inspector.GetShape(g).Clone(), inspector.GetName(g))
            if f == world:
                gid = render.RegisterAnchoredGeometry(source, instance)
            else:
                gid = render.RegisterGeometry(source, frame_map[f], instance)
            render.AssignRole(source, gid, inspector.GetPerceptionProperties(g))
    poses = builder.AddNamedSystem("render_poses", RenderPoses([(f, r) for f, r in frame_map.items() if f != world]))
    builder.Connect(scene_graph.get_query_output_port(), poses.get_input_port(0))
    builder.Connect(poses.get_output_port(0), render.get_source_pose_port(source))
    return render, frame_map


def look_at(p_PC: np.ndarray, p_PT: np.ndarray, up_P: np.ndarray) -> RigidTransform:
    """X_PC of a camera at p_PC whose optical axis (+z) passes through p_PT, with `up_P` up.

    Drake's camera frame: +z forward, +x right, +y down in the image.
    """
    z = np.asarray(p_PT, float) - np.asarray(p_PC, float)
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("camera position and look-at point coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up_P, float))
    if np.linalg.norm(x) < 1e-6:
        raise ValueError(f"camera 'up' {tuple(up_P)} is parallel to its optical axis")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), np.asarray(p_PC, float))


def camera_info(config: CameraConfig) -> CameraInfo:
    """Pinhole intrinsics from the configured resolution and vertical field of view."""
    return CameraInfo(width=config.width, height=config.height, fov_y=math.radians(config.fov_y_deg))


def validate_camera_config(config: CameraConfig, body_names: set[str]) -> None:
    if config.width <= 0 or config.height <= 0:
        raise ValueError(f"camera '{config.name}': resolution must be positive, got {config.width}x{config.height}")
    if not (0 < config.fov_y_deg < 180):
        raise ValueError(f"camera '{config.name}': fov_y_deg must be in (0, 180), got {config.fov_y_deg}")
    if not (config.rate_hz > 0 and math.isfinite(config.rate_hz)):
        raise ValueError(f"camera '{config.name}': rate_hz must be positive, got {config.rate_hz}")
    if config.parent != "world" and config.parent not in body_names:
        raise ValueError(f"camera '{config.name}': unknown parent body '{config.parent}'")


def add_rgb_cameras(builder: DiagramBuilder, scene_graph, plant, configs: list[CameraConfig]) -> dict:
    """Adds one `RgbdSensor` per config, all on one `RenderEngineVtk` in a render-only SceneGraph
    (`add_render_scene_graph`: call this after every perception geometry is registered), each
    colour image held by a `ZeroOrderHold` at the camera rate: the renderer and the render
    SceneGraph's pose update run only at those samples, never on a physics step.
    Returns {name: OutputPort of ImageRgba8U}.
    """
    if not configs:
        return {}
    names = [c.name for c in configs]
    if len(set(names)) != len(names):
        raise ValueError(f"camera names must be unique, got {names}")
    body_names = {plant.get_body(b).name() for b in plant.GetBodyIndices(plant.GetModelInstanceByName("rizon4s_ag95"))} \
        if plant.HasModelInstanceNamed("rizon4s_ag95") else set()
    for c in configs:
        validate_camera_config(c, body_names)
    parents = {c.name: (scene_graph.world_frame_id() if c.parent == "world" else
                        plant.GetBodyFrameIdOrThrow(plant.GetBodyByName(c.parent).index())) for c in configs}
    render, frame_map = add_render_scene_graph(builder, scene_graph, extra_frames=parents.values())
    ports = {}
    for c in configs:
        core = RenderCameraCore(RENDERER_NAME, camera_info(c), ClippingRange(c.clipping_near, c.clipping_far),
                                RigidTransform())
        color = ColorRenderCamera(core, show_window=False)
        depth = DepthRenderCamera(core, DepthRange(c.clipping_near * 1.01, c.clipping_far * 0.99))
        parent_id = frame_map[parents[c.name]]
        X_PC = look_at(np.array(c.X_PC_xyz), np.array(c.look_at), np.array(c.up))
        sensor = builder.AddNamedSystem(f"camera_{c.name}", RgbdSensor(parent_id, X_PC, color, depth))
        builder.Connect(render.get_query_output_port(), sensor.query_object_input_port())
        hold = builder.AddNamedSystem(f"camera_{c.name}_sampler",
                                      ZeroOrderHold(1.0 / c.rate_hz, AbstractValue.Make(ImageRgba8U(c.width, c.height))))
        builder.Connect(sensor.color_image_output_port(), hold.get_input_port())
        ports[c.name] = hold.get_output_port()
    return ports


def image_to_rgb(image: ImageRgba8U) -> np.ndarray:
    """H x W x 3 uint8 copy of a Drake RGBA image."""
    return np.array(image.data[:, :, :3], dtype=np.uint8, copy=True)
