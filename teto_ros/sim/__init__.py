"""ESIM-style event simulator, procedural scenes with known motion, exact ground truth.

Public API (contract in docs/ARCHITECTURE.md and docs/simulator.md)::

    scene = make_scene("ego_objects", width=640, height=480, seed=0)
    res = simulate(scene, 1.0)          # res.events, res.frames, res.frame_times_ns, res.gt
    gt = load_ground_truth("bags/sample")
    gt.flow(t0_ns, t1_ns); gt.tracks(xy0, t0_ns, times_ns); gt.moving_mask(t_ns)
"""

from teto_ros.sim.esim import EventGenerator, SimConfig, SimConfigError, SimResult, simulate
from teto_ros.sim.groundtruth import GroundTruth, GroundTruthError, load_ground_truth
from teto_ros.sim.scene import (
    PRESETS,
    AffineMotion,
    Layer,
    Scene,
    SceneError,
    make_scene,
    make_sweep_scene,
)

__all__ = [
    "AffineMotion",
    "EventGenerator",
    "GroundTruth",
    "GroundTruthError",
    "Layer",
    "PRESETS",
    "Scene",
    "SceneError",
    "SimConfig",
    "SimConfigError",
    "SimResult",
    "load_ground_truth",
    "make_scene",
    "make_sweep_scene",
    "simulate",
]
