"""The forward model: parametric containers, scenes, D435-like rendering and sensor noise.

What ``fillmass synth`` draws and renders, with exact ground truth. The reconstruction modules
(clouds, masks, fits) sit beside this package in :mod:`recon` and never import it except in
tests and benchmarks: they see only what a real recording holds.
"""

from .containers import (
    CCM_CONTAINERS,
    BoxContainer,
    Container,
    ContainerKind,
    RoundContainer,
    ccm_container,
    frustum_volume,
    polygon_area_factor,
    random_container,
)
from .render import RenderedFrame, ViewRenderer, iter_recording, render_recording, render_view
from .scene import (
    D435_IMAGER_OFFSETS,
    FILLING_SURFACES,
    FillingType,
    Scene,
    SceneObject,
    Surface,
    pose_matrix,
    random_rig,
    random_scene,
    rig_for_scene,
    worn_view,
)
from .sensor import NoisePool, SensorConfig, align_depth, depth_from_range, depth_noise_std

__all__ = [
    "BoxContainer",
    "CCM_CONTAINERS",
    "Container",
    "ContainerKind",
    "D435_IMAGER_OFFSETS",
    "FILLING_SURFACES",
    "FillingType",
    "NoisePool",
    "RenderedFrame",
    "RoundContainer",
    "Scene",
    "SceneObject",
    "SensorConfig",
    "Surface",
    "ViewRenderer",
    "align_depth",
    "ccm_container",
    "depth_from_range",
    "depth_noise_std",
    "frustum_volume",
    "iter_recording",
    "polygon_area_factor",
    "pose_matrix",
    "random_container",
    "random_rig",
    "random_scene",
    "render_recording",
    "render_view",
    "rig_for_scene",
    "worn_view",
]
