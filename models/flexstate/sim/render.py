"""A small software renderer for the simulators: pinhole camera, painter's-algorithm
triangle fill with Lambert shading, procedural backgrounds, and a camera model for the
finish (optical blur, vignetting, sensor noise, 8-bit quantisation).

Triangles are filled one by one with ``cv2.fillConvexPoly`` (sub-pixel vertex positions),
far to near; at a few hundred triangles a frame this costs about a millisecond, far less
than a vectorised z-buffer in numpy would at 256 x 256.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "Camera",
    "grid_triangles",
    "triangle_shades",
    "triangle_adjacency",
    "fill_triangles",
    "value_noise",
    "finish",
]

_SHIFT = 4                      # sub-pixel bits for cv2 polygon vertices
_SCALE = float(1 << _SHIFT)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at ``position`` looking at ``target`` (world z is up).

    ``focal`` is in pixels; the image is ``size x size`` with the principal point at the
    centre. ``project`` maps world points to pixel ``(u, v)`` and the depth along the view.
    """

    position: np.ndarray
    target: np.ndarray
    focal: float
    size: int = 256
    roll: float = 0.0           # radians, about the view axis

    def basis(self) -> np.ndarray:
        """Rows: right, down, forward (camera axes in world coordinates)."""
        fwd = np.asarray(self.target, float) - np.asarray(self.position, float)
        fwd /= np.linalg.norm(fwd)
        up_world = np.array([0.0, 0.0, 1.0])
        if abs(fwd @ up_world) > 0.99:      # looking straight down: world y is "up" in the image
            up_world = np.array([0.0, 1.0, 0.0])
        right = np.cross(fwd, up_world)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        c, s = np.cos(self.roll), np.sin(self.roll)
        right, down = c * right + s * down, -s * right + c * down
        return np.stack([right, down, fwd])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, 3)`` world points -> ``(N, 2)`` pixel coordinates and ``(N,)`` depths."""
        cam = (np.asarray(points, float) - self.position) @ self.basis().T
        depth = np.maximum(cam[:, 2], 1e-6)
        c = (self.size - 1) / 2.0
        uv = np.empty((len(points), 2))
        uv[:, 0] = c + self.focal * cam[:, 0] / depth
        uv[:, 1] = c + self.focal * cam[:, 1] / depth
        return uv, depth


def grid_triangles(nx: int, ny: int, offset: int = 0) -> np.ndarray:
    """``(2*(nx-1)*(ny-1), 3)`` vertex indices of a row-major ``ny x nx`` grid."""
    i, j = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    a = (i * nx + j).ravel() + offset
    b, c, d = a + 1, a + nx + 1, a + nx
    # Alternate the diagonal so the shading has no global direction.
    flip = ((i + j) % 2 == 1).ravel()
    t1 = np.where(flip[:, None], np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    t2 = np.where(flip[:, None], np.stack([b, c, d], 1), np.stack([a, c, d], 1))
    return np.concatenate([t1, t2])


def triangle_shades(
    vertices: np.ndarray, triangles: np.ndarray, eye: np.ndarray, light: np.ndarray,
    albedo: np.ndarray | float, ambient: float, translucency: float = 0.0,
    vertex_normals: np.ndarray | None = None, albedo_back: np.ndarray | float | None = None,
) -> np.ndarray:
    """Lambert shade (grey level: ``albedo`` times 0..1) of each triangle, seen from ``eye``.

    The visible side's normal faces the eye; that side is lit directly if the light is on
    the same side, otherwise only by ``ambient`` plus the light that passes through a thin
    cloth (``translucency``). With ``vertex_normals`` a triangle uses the mean of its
    vertices' normals (smooth shading) instead of its face normal. ``albedo_back`` is the
    albedo of the side opposite the normal (a cloth with a right and a wrong side).
    """
    p0, p1, p2 = (vertices[triangles[:, k]] for k in range(3))
    if vertex_normals is None:
        n = np.cross(p1 - p0, p2 - p0)
    else:
        n = vertex_normals[triangles].sum(axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    centre = (p0 + p1 + p2) / 3.0
    facing = np.sign(np.sum(n * (eye - centre), axis=1))
    facing[facing == 0] = 1.0
    ndl = (n * facing[:, None]) @ (light / np.linalg.norm(light))
    lit = ambient + (1.0 - ambient) * np.clip(ndl, 0.0, None) + translucency * np.clip(-ndl, 0.0, None)
    if albedo_back is None:
        return np.asarray(albedo) * lit
    return np.where(facing > 0, albedo, albedo_back) * lit


def triangle_adjacency(triangles: np.ndarray) -> np.ndarray:
    """``(T, T)`` bool: triangles that share a vertex (a triangle is adjacent to itself)."""
    n_vertices = int(triangles.max()) + 1
    incidence = np.zeros((len(triangles), n_vertices), dtype=np.float32)
    np.put_along_axis(incidence, triangles, 1.0, axis=1)
    return (incidence @ incidence.T) > 0


def fill_triangles(
    image: np.ndarray, uv: np.ndarray, depth: np.ndarray, triangles: np.ndarray, values: np.ndarray,
    *, occlusion_step: float | None = None, adjacency: np.ndarray | None = None,
    occlusion_dim: float = 0.5, occlusion_width: int = 2,
) -> None:
    """Fill triangles into ``image`` (float32, in place), far ones first.

    With ``occlusion_step`` (a depth jump, in the units of ``depth``) and ``adjacency``
    (:func:`triangle_adjacency`), a pixel whose neighbour (up to ``occlusion_width``
    pixels away along a row or column) shows a nearer surface, more than the step nearer
    and not a neighbouring triangle of the same sheet, is darkened by ``occlusion_dim``:
    the contact shadow where one layer of cloth lies over or passes in front of another.
    Without it such an edge would be invisible whenever both layers happen to be lit alike.
    """
    tri_depth = depth[triangles].mean(axis=1)
    order = np.argsort(-tri_depth, kind="stable")
    pts = np.round(uv[triangles[order]] * _SCALE).astype(np.int32)     # (T, 3, 2)
    ids = np.zeros(image.shape, dtype=np.int32)                          # 0: nothing drawn
    for k, poly in enumerate(pts, start=1):
        cv2.fillConvexPoly(ids, poly, k, lineType=cv2.LINE_8, shift=_SHIFT)
    drawn = ids > 0
    vals = np.concatenate([[0.0], values[order].astype(np.float32)])
    image[drawn] = vals[ids[drawn]]
    if occlusion_step is None:
        return
    if adjacency is None:
        raise ValueError("occlusion shading needs the triangle adjacency")
    dbuf = np.concatenate([[1e9], tri_depth[order]])[ids]     # background: infinitely far
    tri = np.concatenate([[0], order])[ids]                  # triangle index per pixel
    shadowed = np.zeros(image.shape, dtype=bool)
    for axis in (0, 1):
        for shift in range(1, occlusion_width + 1):
            for sign in (1, -1):
                nb_d = np.roll(dbuf, sign * shift, axis=axis)
                cand = drawn & (dbuf - nb_d > occlusion_step)
                if cand.any():
                    nb_t = np.roll(tri, sign * shift, axis=axis)
                    cand[cand] = ~adjacency[tri[cand], nb_t[cand]]
                    shadowed |= cand
    image[shadowed] *= 1.0 - occlusion_dim


def value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth random field in [0, 1] of shape ``(size, size)``: a ``cells x cells`` grid
    of random values, upsampled bicubically."""
    coarse = rng.random((cells + 3, cells + 3)).astype(np.float32)
    big = cv2.resize(coarse, (size + 3 * size // cells, size + 3 * size // cells),
                     interpolation=cv2.INTER_CUBIC)
    off = (big.shape[0] - size) // 2
    out = big[off:off + size, off:off + size]
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def finish(
    image: np.ndarray, rng: np.random.Generator, *, blur_sigma: float, noise_sigma: float,
    gain: float = 1.0, offset: float = 0.0, vignette: np.ndarray | None = None,
) -> np.ndarray:
    """Camera model on a float image in grey levels: optical blur, exposure (gain, offset),
    vignetting, Gaussian sensor noise, then clip and round to uint8."""
    out = image
    if blur_sigma > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma)
    out = out * gain + offset
    if vignette is not None:
        out = out * vignette
    if noise_sigma > 0:
        out = out + rng.standard_normal(out.shape, dtype=np.float32) * noise_sigma
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
