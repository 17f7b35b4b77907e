"""Helpers of the frame-interpolation tests: small simulated scenes with exact ground truth."""

from __future__ import annotations

import numpy as np

from teto_ros.sim.scene import AffineMotion, Layer, Scene
from teto_ros.vfi.base import Interval

W, H = 160, 120


def translating_scene(velocity=(300.0, -150.0), width=W, height=H, seed=3) -> Scene:
    """A textured background translating at ``velocity`` px/s: the flow is known exactly."""
    bg = Layer(
        name="background",
        kind="background",
        texture={"kind": "mixed", "seed": seed, "cell": 10.0},
        motion=AffineMotion(pivot=(width / 2, height / 2), velocity=tuple(velocity)),
    )
    return Scene(width=width, height=height, layers=[bg])


def occlusion_scene(width=W, height=H, background_velocity=(0.0, 0.0)) -> Scene:
    """A textured background (static by default) with a fast textured disc passing in front
    of it."""
    bg = Layer(
        name="background",
        kind="background",
        texture={"kind": "mixed", "seed": 5, "cell": 8.0},
        motion=AffineMotion(pivot=(width / 2, height / 2), velocity=tuple(background_velocity)),
    )
    obj = Layer(
        name="object0",
        kind="object",
        texture={"kind": "checker", "seed": 9, "cell": 6.0},
        motion=AffineMotion(pivot=(40.0, 60.0), velocity=(800.0, 0.0)),
        center=(40.0, 60.0),
        size=(22.0, 22.0),
        shape_n=2.0,
        independent=True,
    )
    return Scene(width=width, height=height, layers=[bg, obj])


def ego_occlusion_scene(width=W, height=H) -> Scene:
    """The occlusion scene with the background translating at (200, 100) px/s (ego-motion)."""
    return occlusion_scene(width, height, background_velocity=(200.0, 100.0))


def interval_of(res, i: int = 1) -> Interval:
    """The interval between frames i and i + 1 of a simulation, with context events."""
    from teto_ros.bench.vfi import sim_intervals

    return sim_intervals(res)[i]


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB) of two uint8 images on [0, 1], optionally over a pixel mask."""
    d = (a.astype(np.float64) - b.astype(np.float64)) / 255.0
    if mask is not None:
        d = d[mask]
    return float(10.0 * np.log10(1.0 / max(np.mean(d**2), 1e-12)))


def truth(res, times) -> list[np.ndarray]:
    """The simulator's rendering of the scene at each time (ns): the true intermediate frames."""
    from teto_ros.sim.render import Renderer

    ren = Renderer(res.gt.scene)
    return [ren.render_rgb8(res.gt.tau(t)) for t in times]
