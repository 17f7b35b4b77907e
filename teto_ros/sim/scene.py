"""Scenes with known motion: layers of textures under smooth affine motions.

Coordinates: pixel centres at integer (x, y), x to the right, y down. Every layer has
*reference* coordinates equal to its image coordinates at scene time tau = 0. Its motion maps a
reference point p to its image position at time tau (seconds of scene time):

    x(tau) = s(tau) R(theta(tau)) (p - c) + c + d(tau)

with pivot c, translation d(tau) = v tau + a (sin(2 pi f tau + phi) - sin(phi)),
rotation theta(tau) = omega tau + a_rot sin(2 pi f_rot tau), and log-zoom
ln s(tau) = kappa tau + a_zoom sin(2 pi f_zoom tau). So A(0) is the identity, motions are
smooth (C-infinity), and the map between any two times is the exact affine A(t1) A(t0)^-1.

Layer order: ``scene.layers[0]`` is the background (covers everything; ego-motion),
the others are objects drawn in list order (later ones occlude earlier ones). An object's
extent is a superellipse ``|u/a|^n + |v/b|^n <= 1`` in its centred, rotated reference frame
(n = 2 ellipse, larger n: rounded rectangle).

A :class:`Scene` is fully described by a JSON-able dict (:meth:`Scene.to_dict`): seeds and
motion parameters, so ground truth can be recomputed for any times.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np


class SceneError(ValueError):
    """A scene description that is not valid (names the field that is wrong)."""


@dataclass
class AffineMotion:
    """Smooth affine motion of one layer (see module docstring). Angles in rad, times in s."""

    pivot: tuple[float, float] = (0.0, 0.0)
    velocity: tuple[float, float] = (0.0, 0.0)  # px/s
    amplitude: tuple[float, float] = (0.0, 0.0)  # px
    frequency_hz: float = 0.0
    phase: tuple[float, float] = (0.0, 0.0)  # rad
    omega: float = 0.0  # rad/s
    rot_amplitude: float = 0.0  # rad
    rot_frequency_hz: float = 0.0
    zoom_rate: float = 0.0  # d ln s / dt, 1/s
    zoom_amplitude: float = 0.0  # ln s
    zoom_frequency_hz: float = 0.0

    def params(self, tau):
        """(dx, dy, theta, log_s) at scene times ``tau`` (float or array)."""
        tau = np.asarray(tau, dtype=np.float64)
        w = 2 * np.pi * self.frequency_hz
        px, py = self.phase
        dx = self.velocity[0] * tau + self.amplitude[0] * (np.sin(w * tau + px) - np.sin(px))
        dy = self.velocity[1] * tau + self.amplitude[1] * (np.sin(w * tau + py) - np.sin(py))
        th = (self.omega * tau
              + self.rot_amplitude * np.sin(2 * np.pi * self.rot_frequency_hz * tau))
        ls = (self.zoom_rate * tau
              + self.zoom_amplitude * np.sin(2 * np.pi * self.zoom_frequency_hz * tau))
        return dx, dy, th, ls

    def matrix(self, tau: float) -> np.ndarray:
        """The 2x3 forward map reference -> image at scene time ``tau`` (float64)."""
        dx, dy, th, ls = (float(v) for v in self.params(tau))
        s = math.exp(ls)
        c, sn = s * math.cos(th), s * math.sin(th)
        cx, cy = self.pivot
        lin = np.array([[c, -sn], [sn, c]])
        t = np.array([cx + dx, cy + dy]) - lin @ np.array([cx, cy])
        return np.hstack([lin, t[:, None]])

    def is_static(self) -> bool:
        return not any(
            [
                any(self.velocity),
                any(self.amplitude) and self.frequency_hz,
                self.omega,
                self.rot_amplitude and self.rot_frequency_hz,
                self.zoom_rate,
                self.zoom_amplitude and self.zoom_frequency_hz,
            ]
        )

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict, where: str = "motion") -> "AffineMotion":
        if not isinstance(d, dict):
            raise SceneError(f"{where}: expected a dict, got {type(d).__name__}")
        known = set(cls.__dataclass_fields__)
        bad = set(d) - known
        if bad:
            raise SceneError(f"{where}: unknown field(s) {sorted(bad)}")
        kw = {}
        for k, v in d.items():
            try:
                if (isinstance(getattr(cls, k, None), tuple)
                    or k in ("pivot", "velocity", "amplitude", "phase")):
                    if len(v) != 2:
                        raise TypeError
                    kw[k] = (float(v[0]), float(v[1]))
                else:
                    kw[k] = float(v)
            except (TypeError, ValueError):
                raise SceneError(f"{where}.{k}: bad value {v!r}") from None
            vals = kw[k] if isinstance(kw[k], tuple) else (kw[k],)
            if not all(math.isfinite(x) for x in vals):
                raise SceneError(f"{where}.{k}: not finite: {v!r}")
        return cls(**kw)


def invert_affine(m: np.ndarray) -> np.ndarray:
    """Inverse of a 2x3 affine map."""
    lin = m[:, :2]
    inv = np.linalg.inv(lin)
    return np.hstack([inv, -(inv @ m[:, 2:3])])


def compose_affine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a o b (apply b first)."""
    return np.hstack([a[:, :2] @ b[:, :2], a[:, :2] @ b[:, 2:3] + a[:, 2:3]])


@dataclass
class Layer:
    """One scene layer. ``kind`` is "background" or "object".

    Objects: ``center`` (reference position of the shape centre), superellipse semi-axes
    ``size`` = (a, b) px, exponent ``shape_n``, shape orientation ``angle`` (rad).
    ``independent``: the layer counts in the moving-object mask (True for objects).
    """

    name: str
    kind: str
    texture: dict
    motion: AffineMotion
    center: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (0.0, 0.0)
    shape_n: float = 2.0
    angle: float = 0.0
    independent: bool = False

    def inside_ref(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        """Hard membership of reference points (arrays) in the object's shape."""
        if self.kind == "background":
            return np.ones(np.broadcast(px, py).shape, bool)
        return self.shape_field(px, py) <= 0.0

    def shape_field(self, px, py):
        """Approximate signed distance (px) to the shape boundary, negative inside."""
        u0 = np.asarray(px, np.float64) - self.center[0]
        v0 = np.asarray(py, np.float64) - self.center[1]
        ca, sa = math.cos(self.angle), math.sin(self.angle)
        u = ca * u0 + sa * v0
        v = -sa * u0 + ca * v0
        a, b = self.size
        n = self.shape_n
        r = (np.abs(u / a) ** n + np.abs(v / b) ** n) ** (1.0 / n)
        return (r - 1.0) * min(a, b)

    def bbox_ref(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) reference-space bounding box (conservative)."""
        if self.kind == "background":
            raise SceneError("background has no bounding box")
        r = math.hypot(*self.size)
        cx, cy = self.center
        return cx - r, cy - r, cx + r, cy + r

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "texture": dict(self.texture),
            "motion": self.motion.to_dict(),
            "center": list(self.center),
            "size": list(self.size),
            "shape_n": self.shape_n,
            "angle": self.angle,
            "independent": self.independent,
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "layer") -> "Layer":
        if not isinstance(d, dict):
            raise SceneError(f"{where}: expected a dict, got {type(d).__name__}")
        for k in ("name", "kind", "texture", "motion"):
            if k not in d:
                raise SceneError(f"{where}: missing field {k!r}")
        kind = d["kind"]
        if kind not in ("background", "object"):
            raise SceneError(f"{where}.kind: must be 'background' or 'object', got {kind!r}")
        if not isinstance(d["texture"], dict):
            raise SceneError(f"{where}.texture: expected a dict")
        try:
            layer = cls(
                name=str(d["name"]),
                kind=kind,
                texture=dict(d["texture"]),
                motion=AffineMotion.from_dict(d["motion"], f"{where}.motion"),
                center=tuple(float(v) for v in d.get("center", (0.0, 0.0))),
                size=tuple(float(v) for v in d.get("size", (0.0, 0.0))),
                shape_n=float(d.get("shape_n", 2.0)),
                angle=float(d.get("angle", 0.0)),
                independent=bool(d.get("independent", kind == "object")),
            )
        except (TypeError, ValueError) as exc:
            if isinstance(exc, SceneError):
                raise
            raise SceneError(f"{where}: bad value ({exc})") from None
        if kind == "object":
            if len(layer.size) != 2 or min(layer.size) <= 0:
                raise SceneError(f"{where}.size: object semi-axes must be > 0, got {layer.size}")
            if layer.shape_n < 1:
                raise SceneError(f"{where}.shape_n: must be >= 1, got {layer.shape_n}")
        return layer


@dataclass
class Scene:
    """A simulated scene: sensor size and the layers drawn back to front (each a texture
    with its motion), with a name, the seed it was made from and free-form metadata.
    """
    width: int
    height: int
    layers: list[Layer]
    name: str = "custom"
    seed: int = 0
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if int(self.width) < 2 or int(self.height) < 2:
            raise SceneError(f"scene size must be at least 2x2, got {self.width}x{self.height}")
        if not self.layers or self.layers[0].kind != "background":
            raise SceneError("scene.layers[0] must be the background layer")
        if any(lay.kind != "object" for lay in self.layers[1:]):
            raise SceneError("scene.layers[1:] must all be objects")
        self.width, self.height = int(self.width), int(self.height)

    @property
    def background(self) -> Layer:
        return self.layers[0]

    @property
    def objects(self) -> list[Layer]:
        return self.layers[1:]

    def to_dict(self) -> dict:
        return {
            "format": "teto_ros.sim.scene/1",
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "seed": self.seed,
            "meta": dict(self.meta),
            "layers": [lay.to_dict() for lay in self.layers],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Scene":
        if not isinstance(d, dict):
            raise SceneError(f"scene: expected a dict, got {type(d).__name__}")
        for k in ("width", "height", "layers"):
            if k not in d:
                raise SceneError(f"scene: missing field {k!r}")
        if not isinstance(d["layers"], list):
            raise SceneError("scene.layers: expected a list")
        layers = [Layer.from_dict(ld, f"scene.layers[{i}]") for i, ld in enumerate(d["layers"])]
        try:
            return cls(
                width=int(d["width"]),
                height=int(d["height"]),
                layers=layers,
                name=str(d.get("name", "custom")),
                seed=int(d.get("seed", 0)),
                meta=dict(d.get("meta", {})),
            )
        except (TypeError, ValueError) as exc:
            if isinstance(exc, SceneError):
                raise
            raise SceneError(f"scene: bad value ({exc})") from None


PRESETS = ("ego_objects", "ego_only", "objects_only", "static")


def _ego_motion(rng, w, h, k, speed):
    ang = rng.uniform(0, 2 * np.pi)
    v = speed * k * rng.uniform(35, 60)
    return AffineMotion(
        pivot=(0.5 * (w - 1), 0.5 * (h - 1)),
        velocity=(v * math.cos(ang), v * math.sin(ang)),
        amplitude=(speed * k * rng.uniform(8, 18), speed * k * rng.uniform(8, 18)),
        frequency_hz=float(rng.uniform(0.5, 0.9)),
        phase=(float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))),
        omega=speed * float(rng.uniform(-0.12, 0.12)),
        rot_amplitude=speed * float(rng.uniform(0.02, 0.05)),
        rot_frequency_hz=float(rng.uniform(0.3, 0.7)),
        zoom_rate=speed * float(rng.uniform(-0.06, 0.06)),
        zoom_amplitude=speed * float(rng.uniform(0.01, 0.03)),
        zoom_frequency_hz=float(rng.uniform(0.3, 0.7)),
    )


def _object(rng, i, n, w, h, k, speed, tex_seed, base_phi):
    a = k * rng.uniform(45, 95)
    b = a * rng.uniform(0.55, 1.0)
    # centres spread on a jittered ellipse around the frame centre; drift roughly across the
    # frame (towards the centre +- 60 deg) so objects pass each other and occlude; bounded wobble
    phi = base_phi + 2 * np.pi * (i + rng.uniform(-0.2, 0.2)) / max(n, 1)
    cx = 0.5 * w + np.cos(phi) * rng.uniform(0.15, 0.28) * w
    cy = 0.5 * h + np.sin(phi) * rng.uniform(0.15, 0.28) * h
    ang = math.atan2(0.5 * h - cy, 0.5 * w - cx) + rng.uniform(-np.pi / 3, np.pi / 3)
    v = speed * k * rng.uniform(15, 45)
    motion = AffineMotion(
        pivot=(float(cx), float(cy)),
        velocity=(v * math.cos(ang), v * math.sin(ang)),
        amplitude=(speed * k * rng.uniform(30, 70), speed * k * rng.uniform(30, 70)),
        frequency_hz=float(rng.uniform(0.3, 0.6)),
        phase=(float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))),
        omega=speed * float(rng.choice([-1, 1]) * rng.uniform(0.2, 0.8)),
        rot_amplitude=speed * float(rng.uniform(0.0, 0.1)),
        rot_frequency_hz=float(rng.uniform(0.3, 0.8)),
        zoom_rate=speed * float(rng.uniform(-0.1, 0.1)),
        zoom_amplitude=speed * float(rng.uniform(0.0, 0.05)),
        zoom_frequency_hz=float(rng.uniform(0.3, 0.8)),
    )
    kinds = ["mixed", "checker", "blobs"]
    return Layer(
        name=f"object{i}",
        kind="object",
        texture={"kind": kinds[i % len(kinds)], "seed": int(tex_seed),
                 "cell": float(k * rng.uniform(10, 18))},
        motion=motion,
        center=(float(cx), float(cy)),
        size=(float(a), float(b)),
        shape_n=float(rng.choice([2.0, 2.0, 4.0, 8.0])),
        angle=float(rng.uniform(0, np.pi)),
        independent=True,
    )


def make_scene(name: str = "ego_objects", width: int = 640, height: int = 480, seed: int = 0,
               **overrides) -> Scene:
    """A preset scene with known motion.

    Presets: ``"ego_objects"`` (background under ego-motion + 2-3 moving objects),
    ``"ego_only"`` (ego-motion, no objects), ``"objects_only"`` (static background, 2-3 objects),
    ``"static"`` (nothing moves; only noise events).

    Overrides: ``n_objects`` (int), ``speed`` (scale on all motions, default 1),
    ``ego_speed`` / ``object_speed`` (extra scales), ``background_texture`` (kind),
    ``texture_cell`` (background feature size in px at 640 wide).
    Pixel quantities scale with ``width / 640``.
    """
    if name not in PRESETS:
        raise SceneError(f"make_scene: unknown scene {name!r} (presets: {', '.join(PRESETS)})")
    allowed = {"n_objects", "speed", "ego_speed", "object_speed", "background_texture",
               "texture_cell"}
    bad = set(overrides) - allowed
    if bad:
        raise SceneError(f"make_scene: unknown override(s) {sorted(bad)} (allowed: "
                         f"{sorted(allowed)})")
    width, height, seed = int(width), int(height), int(seed)
    if width < 8 or height < 8:
        raise SceneError(f"make_scene: size must be at least 8x8, got {width}x{height}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7001]))
    k = width / 640.0
    speed = float(overrides.get("speed", 1.0))
    ego_speed = speed * float(overrides.get("ego_speed", 1.0))
    obj_speed = speed * float(overrides.get("object_speed", 1.0))
    tex_seeds = rng.integers(0, 2**31 - 1, size=16)

    bg_kind = overrides.get("background_texture", "mixed")
    if name in ("ego_objects", "ego_only"):
        bg_motion = _ego_motion(rng, width, height, k, ego_speed)
    else:
        # keep the random stream aligned across presets
        _ego_motion(rng, width, height, k, ego_speed)
        bg_motion = AffineMotion(pivot=(0.5 * (width - 1), 0.5 * (height - 1)))
    cell = float(overrides.get("texture_cell", 28.0)) * k
    layers = [
        Layer(
            name="background",
            kind="background",
            texture={"kind": bg_kind, "seed": int(tex_seeds[0]), "cell": cell},
            motion=bg_motion,
            independent=False,
        )
    ]
    if name in ("ego_objects", "objects_only"):
        n_obj = int(overrides.get("n_objects", int(rng.integers(2, 4))))
        if n_obj < 0 or n_obj > 15:
            raise SceneError(f"make_scene: n_objects must be in 0..15, got {n_obj}")
        base_phi = float(rng.uniform(0, 2 * np.pi))
        for i in range(n_obj):
            layers.append(_object(rng, i, n_obj, width, height, k, obj_speed, tex_seeds[1 + i],
                                  base_phi))
    return Scene(width=width, height=height, layers=layers, name=name, seed=seed,
                 meta={"overrides": dict(overrides)})


def make_sweep_scene(width: int = 640, height: int = 480, seed: int = 0, speed: float = 300.0,
                     rotation: float = 0.0, zoom: float = 0.0, n_objects: int = 0,
                     object_speed: float = 600.0, texture_cell: float = 28.0,
                     texture: str = "mixed") -> Scene:
    """A scene whose motion is given in pixels per second, for sweeps over speed and event rate.

    The background translates at ``speed`` px/s in a random direction (with a +-15 % wobble so
    the speed is not exactly constant), rotates about the frame centre at ``rotation`` rad/s and
    zooms with a peak log-rate of ``zoom`` 1/s (``ln s = zoom / (2 pi f) sin(2 pi f tau)``,
    f = 0.25 Hz: the zoom is bounded over long sequences). ``n_objects`` objects swing across the
    frame centre (so they occlude the background and each other) with a peak speed of
    ``object_speed`` px/s. ``texture_cell`` is the background feature size in px (smaller: more
    edges, more events per pixel of motion). Unlike :func:`make_scene`, pixel quantities are
    not scaled with the width.

    Args:
        width: sensor width in pixels.
        height: sensor height in pixels.
        seed: seeds directions, phases, object shapes and textures.
        speed: background translation speed (px/s).
        rotation: background rotation rate (rad/s).
        zoom: peak background zoom log-rate (1/s).
        n_objects: independently moving occluders (0..15).
        object_speed: their peak speed (px/s).
        texture_cell: background feature size (px).
        texture: background texture kind (:data:`teto_ros.sim.textures.KINDS`).

    Returns:
        The :class:`Scene` (name ``"sweep"``, its parameters in ``meta``).
    """
    width, height, seed = int(width), int(height), int(seed)
    if width < 8 or height < 8:
        raise SceneError(f"make_sweep_scene: size must be at least 8x8, got {width}x{height}")
    if not 0 <= int(n_objects) <= 15:
        raise SceneError(f"make_sweep_scene: n_objects must be in 0..15, got {n_objects}")
    checks = (("speed", speed), ("object_speed", object_speed), ("texture_cell", texture_cell))
    for name, v in checks:
        if not (math.isfinite(float(v)) and float(v) >= 0):
            raise SceneError(f"make_sweep_scene: {name} must be a finite number >= 0, got {v!r}")
    if float(texture_cell) <= 0:
        raise SceneError(f"make_sweep_scene: texture_cell must be > 0, got {texture_cell!r}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7002]))
    tex_seeds = rng.integers(0, 2**31 - 1, size=16)
    centre = (0.5 * (width - 1), 0.5 * (height - 1))
    ang = float(rng.uniform(0, 2 * np.pi))
    f_w = 0.5  # wobble frequency (Hz): peak extra speed 2 pi f a = 0.15 speed
    a_w = 0.15 * float(speed) / (2 * np.pi * f_w)
    f_zoom = 0.25
    bg = AffineMotion(
        pivot=centre,
        velocity=(float(speed) * math.cos(ang), float(speed) * math.sin(ang)),
        amplitude=(a_w * abs(math.sin(ang)), a_w * abs(math.cos(ang))),  # across the drift
        frequency_hz=f_w,
        phase=(float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, 2 * np.pi))),
        omega=float(rotation),
        zoom_amplitude=float(zoom) / (2 * np.pi * f_zoom),
        zoom_frequency_hz=f_zoom if zoom else 0.0,
    )
    layers = [Layer(name="background", kind="background",
                    texture={"kind": str(texture), "seed": int(tex_seeds[0]),
                             "cell": float(texture_cell)},
                    motion=bg, independent=False)]
    kinds = ["checker", "blobs", "mixed"]
    size0 = 0.09 * min(width, height) + 0.06 * max(width, height)
    for i in range(int(n_objects)):
        a = size0 * rng.uniform(0.8, 1.2)
        b = a * rng.uniform(0.6, 1.0)
        # start off-centre; swing through the frame centre: the objects cross and occlude
        phi = 2 * np.pi * (i + rng.uniform(-0.2, 0.2)) / max(int(n_objects), 1)
        swing = 0.3 * min(width, height) * rng.uniform(0.8, 1.2)
        f = float(object_speed) / (2 * np.pi * swing) if object_speed else 0.0
        cx = centre[0] + 0.12 * width * math.cos(phi)
        cy = centre[1] + 0.12 * height * math.sin(phi)
        dirn = phi + np.pi / 2 + rng.uniform(-0.4, 0.4)
        motion = AffineMotion(
            pivot=(float(cx), float(cy)),
            amplitude=(swing * math.cos(dirn), swing * math.sin(dirn)),
            frequency_hz=f,
            phase=(float(i * 2.1), float(i * 2.1)),
            omega=float(rng.choice([-1, 1]) * rng.uniform(0.2, 0.6)),
        )
        layers.append(Layer(
            name=f"object{i}", kind="object",
            texture={"kind": kinds[i % 3], "seed": int(tex_seeds[1 + i]),
                     "cell": float(rng.uniform(10, 18))},
            motion=motion, center=(float(cx), float(cy)), size=(float(a), float(b)),
            shape_n=float(rng.choice([2.0, 4.0, 8.0])), angle=float(rng.uniform(0, np.pi)),
            independent=True,
        ))
    meta = {"sweep": {"speed": float(speed), "rotation": float(rotation), "zoom": float(zoom),
                      "n_objects": int(n_objects), "object_speed": float(object_speed),
                      "texture_cell": float(texture_cell), "texture": str(texture)}}
    return Scene(width=width, height=height, layers=layers, name="sweep", seed=seed, meta=meta)
