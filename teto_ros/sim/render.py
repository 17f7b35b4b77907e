"""Render a :class:`~teto_ros.sim.scene.Scene` at any scene time (bilinear, inverse affine maps).

Sampling is exact bilinear in float32 (torch ``grid_sample``, align_corners): OpenCV's
``warpAffine`` rounds sample positions to 1/32 px, which would turn smooth motion into a
staircase in time and put periodic artefacts into the event timestamps.

The background texture covers the frame plus a margin and is extended by reflection, so
any ego-motion stays defined. Objects are warped only inside their image bounding box,
with an anti-aliased alpha prerendered in texture space (alpha >= 0.5 exactly where the
analytic shape test of :meth:`Layer.inside_ref` holds, up to bilinear interpolation).
Compositing is "over" in linear intensity, in layer order.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from teto_ros.sim.scene import Layer, Scene, compose_affine, invert_affine
from teto_ros.sim.textures import make_texture


class _LayerTex:
    __slots__ = ("layer", "rgb", "lum", "alpha", "tex_to_ref", "lum_alpha", "rgba", "lum_t",
                 "rgb_t")

    def __init__(self, layer: Layer, scene: Scene):
        self.layer = layer
        if layer.kind == "background":
            m = int(math.ceil(0.25 * max(scene.width, scene.height))) + 2
            h, w = scene.height + 2 * m, scene.width + 2 * m
            self.rgb, self.lum = make_texture(layer.texture, h, w)
            self.alpha = None
            self.tex_to_ref = np.array([[1.0, 0.0, -m], [0.0, 1.0, -m]])
            self.lum_alpha = None
            self.rgba = None
        else:
            x0, y0, x1, y1 = layer.bbox_ref()
            r = 0.5 * max(x1 - x0, y1 - y0)
            size = 2 * int(math.ceil(r)) + 5
            self.rgb, self.lum = make_texture(layer.texture, size, size)
            c = (size - 1) / 2.0
            ox, oy = layer.center[0] - c, layer.center[1] - c
            self.tex_to_ref = np.array([[1.0, 0.0, ox], [0.0, 1.0, oy]])
            vv, uu = np.mgrid[0:size, 0:size].astype(np.float64)
            field = layer.shape_field(uu + ox, vv + oy)
            self.alpha = np.clip(0.5 - field, 0.0, 1.0).astype(np.float32)
            self.lum_alpha = _chw(np.dstack([self.lum, self.alpha]))
            self.rgba = _chw(np.dstack([self.rgb, self.alpha]))
        if self.alpha is None:
            self.lum_t = _chw(self.lum[..., None])
            self.rgb_t = _chw(self.rgb)


def _chw(a: np.ndarray) -> torch.Tensor:
    """(h, w, c) numpy -> (1, c, h, w) float32 tensor."""
    chw = np.ascontiguousarray(np.moveaxis(np.asarray(a, np.float32), -1, 0))
    return torch.from_numpy(chw)[None]


def _affine_grid(theta: np.ndarray, w: int, h: int) -> torch.Tensor:
    """``F.affine_grid(theta[None], [1, C, h, w], align_corners=True)``, by broadcasting.

    A row and a column of normalised coordinates give the same values (tested) at a fraction
    of the cost (torch's CPU version multiplies an (h w, 3) base grid by a 3x2 matrix; it was
    the simulator's largest cost, ~40 % of a 640x480 render).
    """
    t = torch.from_numpy(theta)
    xs = torch.linspace(-1.0, 1.0, w) if w > 1 else torch.zeros(1)
    ys = (torch.linspace(-1.0, 1.0, h) if h > 1 else torch.zeros(1))[:, None]
    grid = torch.empty(1, h, w, 2)
    for k in (0, 1):
        torch.add(xs * t[k, 0] + ys * t[k, 1], t[k, 2], out=grid[0, :, :, k])
    return grid


def _sample(tex: torch.Tensor, m_tex_to_img: np.ndarray, x0: int, y0: int, w: int, h: int,
            padding: str) -> np.ndarray:
    """Bilinear samples of ``tex`` (1, C, th, tw) at the image pixels [x0, x0+w) x [y0, y0+h)
    under the forward map ``m_tex_to_img``; returns (h, w, C) float32."""
    th, tw = tex.shape[2], tex.shape[3]
    inv = invert_affine(m_tex_to_img)  # image -> texture pixels
    # output normalised coords (align_corners=True) -> image pixels -> texture pixels -> normalised
    sx = (w - 1) / 2.0 if w > 1 else 1.0
    sy = (h - 1) / 2.0 if h > 1 else 1.0
    out_to_img = np.array([[sx, 0.0, x0 + sx], [0.0, sy, y0 + sy]])
    tex_to_norm = np.array([[2.0 / max(tw - 1, 1), 0.0, -1.0], [0.0, 2.0 / max(th - 1, 1), -1.0]])
    theta = compose_affine(tex_to_norm, compose_affine(inv, out_to_img))
    with torch.no_grad():
        grid = _affine_grid(theta.astype(np.float32), w, h)
        if w == 1 or h == 1:
            # affine_grid puts a single row/column at 0: place it at the pixel itself
            ys, xs = np.mgrid[y0 : y0 + h, x0 : x0 + w].astype(np.float64)
            u = inv[0, 0] * xs + inv[0, 1] * ys + inv[0, 2]
            v = inv[1, 0] * xs + inv[1, 1] * ys + inv[1, 2]
            g = np.stack([u * 2.0 / max(tw - 1, 1) - 1, v * 2.0 / max(th - 1, 1) - 1], -1)
            grid = torch.from_numpy(g.astype(np.float32))[None]
        out = F.grid_sample(tex, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    return out[0].permute(1, 2, 0).numpy()


class Renderer:
    """Renders luminance (for events) and RGB (for frames) of a scene at scene time ``tau`` (s)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.width, self.height = scene.width, scene.height
        self._tex = [_LayerTex(lay, scene) for lay in scene.layers]

    def _object_roi(self, lt: _LayerTex, m_tex: np.ndarray):
        """Image ROI (x0, y0, x1, y1) covered by an object's texture under map m_tex, or None."""
        s = lt.lum.shape[0]
        corners = np.array([[0, 0, 1], [s - 1, 0, 1], [0, s - 1, 1], [s - 1, s - 1, 1]],
                           np.float64).T
        pts = m_tex @ corners
        x0 = max(int(math.floor(pts[0].min())) - 1, 0)
        y0 = max(int(math.floor(pts[1].min())) - 1, 0)
        x1 = min(int(math.ceil(pts[0].max())) + 2, self.width)
        y1 = min(int(math.ceil(pts[1].max())) + 2, self.height)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, y0, x1, y1

    def _maps(self, tau: float):
        for lt in self._tex:
            yield lt, compose_affine(lt.layer.motion.matrix(tau), lt.tex_to_ref)

    def _composite(self, tau: float, background: str, layer: str) -> np.ndarray:
        """(H, W, C) float32: the background's texture ``background`` with every object's
        texture ``layer`` (C channels, then alpha) blended over it, in layer order."""
        out = None
        for lt, m in self._maps(tau):
            if lt.alpha is None:
                tex = getattr(lt, background)
                out = _sample(tex, m, 0, 0, self.width, self.height, "reflection").copy()
                continue
            roi = self._object_roi(lt, m)
            if roi is None:
                continue
            x0, y0, x1, y1 = roi
            ca = _sample(getattr(lt, layer), m, x0, y0, x1 - x0, y1 - y0, "zeros")
            view = out[y0:y1, x0:x1]
            view += ca[..., -1:] * (ca[..., :-1] - view)
        return out

    def render_lum(self, tau: float) -> np.ndarray:
        """(H, W) float32 luminance in (0, 1] at scene time ``tau``."""
        return self._composite(tau, "lum_t", "lum_alpha")[..., 0]

    def render_rgb(self, tau: float) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] at scene time ``tau``."""
        return self._composite(tau, "rgb_t", "rgba")

    def render_rgb8(self, tau: float) -> np.ndarray:
        return np.clip(self.render_rgb(tau) * 255.0 + 0.5, 0, 255).astype(np.uint8)
