"""RGB cameras: Drake `RgbdSensor`s on one shared VTK renderer, sampled at the camera rate."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange, DepthRenderCamera,
                              MakeRenderEngineVtk, RenderCameraCore, RenderEngineVtkParams)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ZeroOrderHold
from pydrake.systems.sensors import CameraInfo, ImageRgba8U, RgbdSensor

from fvla_drake.config import CameraConfig

RENDERER_NAME = "fvla_vtk"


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
    """Adds one `RgbdSensor` per config, all on one `RenderEngineVtk`, each colour image held by a
    `ZeroOrderHold` at the camera rate: the renderer runs only at those samples, never on a
    physics step. Returns {name: OutputPort of ImageRgba8U}.
    """
    if not configs:
        return {}
    names = [c.name for c in configs]
    if len(set(names)) != len(names):
        raise ValueError(f"camera names must be unique, got {names}")
    if not scene_graph.HasRenderer(RENDERER_NAME):
        scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams()))
    body_names = {plant.get_body(b).name() for b in plant.GetBodyIndices(plant.GetModelInstanceByName("rizon4s_ag95"))} \
        if plant.HasModelInstanceNamed("rizon4s_ag95") else set()
    ports = {}
    for c in configs:
        validate_camera_config(c, body_names)
        core = RenderCameraCore(RENDERER_NAME, camera_info(c), ClippingRange(c.clipping_near, c.clipping_far),
                                RigidTransform())
        color = ColorRenderCamera(core, show_window=False)
        depth = DepthRenderCamera(core, DepthRange(c.clipping_near * 1.01, c.clipping_far * 0.99))
        if c.parent == "world":
            parent_id = scene_graph.world_frame_id()
        else:
            parent_id = plant.GetBodyFrameIdOrThrow(plant.GetBodyByName(c.parent).index())
        X_PC = look_at(np.array(c.X_PC_xyz), np.array(c.look_at), np.array(c.up))
        sensor = builder.AddNamedSystem(f"camera_{c.name}", RgbdSensor(parent_id, X_PC, color, depth))
        builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
        hold = builder.AddNamedSystem(f"camera_{c.name}_sampler",
                                      ZeroOrderHold(1.0 / c.rate_hz, AbstractValue.Make(ImageRgba8U(c.width, c.height))))
        builder.Connect(sensor.color_image_output_port(), hold.get_input_port())
        ports[c.name] = hold.get_output_port()
    return ports


def image_to_rgb(image: ImageRgba8U) -> np.ndarray:
    """H x W x 3 uint8 copy of a Drake RGBA image."""
    return np.array(image.data[:, :, :3], dtype=np.uint8, copy=True)
