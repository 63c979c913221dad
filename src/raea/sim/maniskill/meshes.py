"""The robot's visual meshes, simplified for software rendering (:func:`simplify_robot_meshes`).

Without a GPU, SAPIEN renders through Mesa's lavapipe, whose cost is the triangles it draws, not the
pixels: the Panda's visual meshes (~137k triangles, 88% of the scene's) take ~30 ms of a ~37 ms
128² camera frame here, at 32² as at 128². Simplified to :data:`ROBOT_MESH_KEEP` of their triangles
(quadric decimation, ``fast-simplification``), a frame takes about a third of the time, and the images
barely change (a mean absolute difference of ~0.5 of 255 levels at 128²; see BENCHMARKS.md). Physics is
untouched: collision shapes are separate from visual meshes, so demonstrations and the expert are the
same. Every camera sees the simplified robot, so demos and rollouts render alike; the suite's
fingerprint records it, so a collection begun with ManiSkill's own meshes is not resumed with these.

The ground is drawn coarser too (:func:`coarsen_ground`): ManiSkill's is a 100 x 100-quad plane whose
texture coordinates are affine in position, so :data:`GROUND_QUADS` x :data:`GROUND_QUADS` quads carrying
the same coordinates draw the same image (a mean difference of ~1e-4 of 255 levels) from 0.1% of its
20,000 triangles.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from raea.sim.base import SimError

ROBOT_MESH_KEEP = 0.1
"""Fraction of the robot's visual-mesh triangles kept (1.0: ManiSkill's own meshes)."""

MIN_TRIANGLES = 1000
"""Mesh parts with fewer triangles (fingers, small parts) are left as they are."""

MAX_PART_TRIANGLES = 4000
"""No simplified part keeps more triangles than this: StackCube's Panda carries a wrist camera of 425k
triangles (three times the rest of the robot), which at :data:`ROBOT_MESH_KEEP` alone would still be most
of the scene's triangles."""

GROUND_QUADS = 4
"""Quads per side of the coarsened ground (ManiSkill's has 100)."""

_TEXTURES = ("base_color", "emission", "metallic", "normal", "roughness", "transmission")


def check_keep(keep: float) -> float:
    """``keep`` as a float in (0, 1]; raises :class:`SimError` otherwise."""
    k = float(keep)
    if not 0.0 < k <= 1.0:
        raise SimError(f"robot_mesh_keep must be in (0, 1] (the fraction of triangles kept), got {keep!r}")
    return k


def _textured(material: Any) -> bool:
    return any(getattr(material, f"{t}_texture", None) is not None for t in _TEXTURES)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh."""
    face = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], face)
    return (out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)).astype(np.float32)


_SIMPLIFIED: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
"""This process's simplified meshes by content and ``keep``: every task's scene holds the same robot."""


def _simplified(part: Any, keep: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``part``'s mesh with about ``keep`` of its triangles: vertices welded by position (the file's
    seams would otherwise stay unsimplified), quadric-decimated, smooth normals recomputed."""
    import fast_simplification

    v = np.asarray(part.get_vertices(), np.float32)
    f = np.asarray(part.get_triangles(), np.int64)
    key = hashlib.blake2b(v.tobytes() + f.tobytes() + np.float64(keep).tobytes(), digest_size=16).digest()
    if key not in _SIMPLIFIED:
        welded, inverse = np.unique(np.round(v, 6), axis=0, return_inverse=True)
        faces = inverse.reshape(-1)[f].astype(np.int32)
        pts, tris = fast_simplification.simplify(welded, faces, target_reduction=1.0 - keep)
        pts, tris = np.asarray(pts, np.float32), np.asarray(tris, np.uint32)
        _SIMPLIFIED[key] = (pts, tris, _vertex_normals(pts, tris.astype(np.int64)))
    return _SIMPLIFIED[key]


def _robot_bodies(env: Any) -> list[Any]:
    """The enabled render bodies of ``env``'s robot links (an unwrapped ManiSkill3 CPU environment)."""
    links = set(env.agent.robot.links_map)
    system = env.scene.sub_scenes[0].render_system
    bodies = [b for b in list(system.render_bodies) if b.entity is not None and b.entity.name in links]
    if not bodies:
        raise SimError(f"found no render body of the robot's links {sorted(links)}")
    return bodies


def robot_triangles(env: Any) -> int:
    """Triangles of the robot's visual meshes that ``env`` draws now."""
    return sum(len(p.get_triangles()) for b in _robot_bodies(env) for s in b.render_shapes for p in s.parts)


def simplify_robot_meshes(env: Any, keep: float = ROBOT_MESH_KEEP) -> None:
    """Replaces the visual meshes of ``env``'s robot links by simplified ones, in place.

    ``env`` is an unwrapped ManiSkill3 CPU environment with one sub-scene. Each link's render body is
    disabled and a new one carrying the simplified parts (same materials, poses and scales) is added to
    the link's entity. A part keeps ``keep`` of its triangles, at most :data:`MAX_PART_TRIANGLES`; parts
    with fewer than :data:`MIN_TRIANGLES` triangles or with textures are copied unchanged. Deterministic:
    the same meshes give the same result.

    Raises:
        SimError: ``keep`` outside (0, 1], or no render body of the robot's links is found.
    """
    import sapien.render as sr

    keep = check_keep(keep)
    for body in _robot_bodies(env):
        new = sr.RenderBodyComponent()
        for shape in body.render_shapes:
            for part in shape.parts:
                n = len(part.get_triangles())
                if keep >= 1.0 or n < MIN_TRIANGLES or _textured(part.material):
                    _attach(new, shape, part, *_copy(part))
                else:  # untextured: uvs are never read
                    v, f, normals = _simplified(part, min(keep, MAX_PART_TRIANGLES / n))
                    _attach(new, shape, part, v, f, normals, np.zeros((len(v), 2), np.float32))
        _replace(body, new)


def _replace(body: Any, new: Any) -> None:
    """Draws ``new`` (a render body) in place of ``body``, on the same entity."""
    new.name = body.name
    body.entity.add_component(new)
    body.disable()


def coarsen_ground(env: Any, quads: int = GROUND_QUADS) -> int:
    """Replaces the visual plane of ``env``'s ground by one of ``quads`` x ``quads`` quads, in place.

    The plane's texture coordinates must be affine in its (x, y) positions (ManiSkill's checkered floor),
    so that the coarse plane, given the same affine coordinates, draws the same texture. A ground part that
    is not such a plane is left as it is. Returns the number of parts replaced.
    """
    import sapien.render as sr

    system = env.scene.sub_scenes[0].render_system
    replaced = 0
    for body in list(system.render_bodies):
        if body.entity is None or not body.entity.name.endswith("ground") or not body.is_enabled:
            continue
        new, coarse = sr.RenderBodyComponent(), 0
        for shape in body.render_shapes:
            for part in shape.parts:
                plane = _coarse_plane(part, quads)
                coarse += plane is not None
                _attach(new, shape, part, *(plane if plane is not None else _copy(part)))
        if coarse:
            _replace(body, new)
            replaced += coarse
    return replaced


def _copy(part: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``part``'s vertices, triangles, normals (computed where it has none) and uvs (zeros where none)."""
    v = np.asarray(part.get_vertices(), np.float32)
    f = np.asarray(part.get_triangles(), np.uint32)
    normals = np.asarray(part.get_vertex_normal(), np.float32)
    if normals.shape != v.shape:
        normals = _vertex_normals(v, f.astype(np.int64))
    uvs = np.asarray(part.get_vertex_uv(), np.float32)
    if uvs.shape != (len(v), 2):
        uvs = np.zeros((len(v), 2), np.float32)
    return v, f, normals, uvs


def _attach(
    body: Any, shape: Any, part: Any, v: np.ndarray, f: np.ndarray, normals: np.ndarray, uvs: np.ndarray
) -> None:
    """Adds to ``body`` a mesh of ``part``'s material placed as ``shape`` is."""
    import sapien.render as sr

    copy = sr.RenderShapeTriangleMesh(v, f, normals, uvs, part.material)
    copy.local_pose = shape.local_pose
    copy.scale = shape.scale
    copy.front_face = shape.front_face
    body.attach(copy)


def _coarse_plane(part: Any, quads: int) -> tuple[np.ndarray, ...] | None:
    """``part`` as ``quads`` x ``quads`` quads spanning its extent (the same winding, normal and affine
    texture coordinates), or ``None`` where it is not a flat, affinely textured plane."""
    v, f, normals, uvs = _copy(part)
    if len(f) <= 2 * quads * quads or np.ptp(v[:, 2]) > 1e-6:
        return None
    xy1 = np.c_[v[:, :2], np.ones(len(v))].astype(np.float64)
    affine, *_ = np.linalg.lstsq(xy1, uvs.astype(np.float64), rcond=None)
    if np.abs(xy1 @ affine - uvs).max() > 1e-5:
        return None
    (x0, y0), (x1, y1) = v[:, :2].min(0), v[:, :2].max(0)
    g = np.linspace(0.0, 1.0, quads + 1)
    xx, yy = np.meshgrid(x0 + g * (x1 - x0), y0 + g * (y1 - y0), indexing="ij")
    pts = np.c_[xx.ravel(), yy.ravel(), np.full(xx.size, v[0, 2])].astype(np.float32)
    idx = np.arange((quads + 1) ** 2).reshape(quads + 1, quads + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris = np.concatenate([np.c_[a, b, c], np.c_[a, c, d]]).astype(np.uint32)
    f0 = f[0]
    up = np.cross(v[f0[1]] - v[f0[0]], v[f0[2]] - v[f0[0]])[2]  # keep the original's winding
    if np.sign(np.cross(pts[b[0]] - pts[a[0]], pts[c[0]] - pts[a[0]])[2]) != np.sign(up):
        tris = tris[:, ::-1].copy()
    coarse_uvs = (np.c_[pts[:, :2], np.ones(len(pts))] @ affine).astype(np.float32)
    return pts, tris, np.tile(normals[0], (len(pts), 1)).astype(np.float32), coarse_uvs
