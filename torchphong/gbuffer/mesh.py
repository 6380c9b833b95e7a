"""G-buffers from triangle meshes: mesh loading, and ray casting into a :class:`~torchphong.gbuffer.GBuffer`.

- :func:`load_meshes`: mesh files, ``trimesh`` meshes and scenes into a flat list of triangle meshes;
- :func:`from_mesh`: one ray per pixel through the meshes, seen by kornia ``PinholeCamera`` s (trimesh: Embree
  through ``embreex`` when installed, its pure-numpy intersector otherwise; :func:`available_backends`).

The loading and the packed ray-casting scene here also serve the shadow rays of
:func:`~torchphong.gbuffer.visibility`, so that shadows see exactly the geometry the G-buffer was cast from.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from kornia.color import rgb_to_linear_rgb
from kornia.geometry.camera import PinholeCamera
from kornia.geometry.grid import create_meshgrid
from torch import Tensor

from .._checks import check_backend, check_camera, check_choices, check_materials, check_mesh_material_value
from ..camera import camera_position
from ..material import Material
from .buffer import GBuffer

if TYPE_CHECKING:  # trimesh is the optional ``[mesh]`` extra: imported when a mesh is used
    import trimesh

__all__ = ["from_mesh", "load_meshes", "available_backends", "BACKENDS", "NORMALS", "DEFAULT_MATERIAL",
           "MAX_COORDINATE"]

BACKENDS = ("auto", "embree", "numpy")
NORMALS = ("smooth", "flat", "auto")

# normals="auto" smooths across edges whose faces meet at less than this angle and keeps sharper edges.
CREASE_DEGREES = 30.0

# Vertex coordinates beyond this magnitude count as unusable, like NaN and Inf: Embree intersects in float32 and
# the shading squares lengths in float32 (largest about 3.4e38), so larger values overflow to inf on the way.
MAX_COORDINATE = 1e18

# What from_mesh shades a mesh with when no material is given (its colours, if any, modulate the diffuse).
DEFAULT_MATERIAL = Material(ambient=0.1, diffuse=0.8, specular=0.3, shininess=32.0)


def _trimesh():
    try:
        import trimesh
    except ImportError as exc:  # pragma: no cover - trimesh is in every test environment
        raise ImportError("from_mesh needs trimesh: pip install 'torchphong[mesh]'") from exc
    return trimesh


def available_backends() -> tuple[str, ...]:
    """The ray casting backends usable here: ``("embree", "numpy")`` with ``embreex`` installed, else ``("numpy",)``.

    Example:
        >>> "numpy" in available_backends()
        True
    """
    return ("embree", "numpy") if _trimesh().ray.has_embree else ("numpy",)


def load_meshes(sources: Any) -> list[trimesh.Trimesh]:
    """Load mesh files (or pass meshes through) into a flat list of triangle meshes, world frame.

    Args:
        sources: a path, a ``trimesh.Trimesh``, a ``trimesh.Scene`` (its geometry with the scene graph's
            transforms applied), or a sequence of those.

    Returns:
        One ``trimesh.Trimesh`` per geometry, in order.

    Raises:
        ValueError: a file that does not exist or trimesh cannot read, a folder, a mesh without triangles, or a
            mesh without one face whose vertices are finite and at most ``MAX_COORDINATE`` (1e18) in magnitude.

    Example:
        >>> import trimesh
        >>> [len(m.faces) for m in load_meshes([trimesh.creation.box(), trimesh.creation.icosphere(1)])]
        [12, 80]
    """
    return [m for group in _load_groups(sources) for m in group]


def _load_groups(sources: Any) -> list[list[trimesh.Trimesh]]:
    """One group of meshes per source (a Scene or a file with several geometries is one group)."""
    trimesh = _trimesh()
    if isinstance(sources, (str, Path, trimesh.Trimesh, trimesh.Scene)):
        sources = [sources]
    if not isinstance(sources, Sequence) or len(sources) == 0:
        raise ValueError(f"meshes: expected a mesh, a path or a non-empty sequence of them, got {sources!r}")
    return [_load_one(s, f"meshes[{i}]") for i, s in enumerate(sources)]


def _load_one(source: Any, name: str) -> list[trimesh.Trimesh]:
    trimesh = _trimesh()
    if isinstance(source, (str, Path)):
        path = Path(source)
        if path.is_dir():
            raise ValueError(f"{name}: expected a mesh file, got the folder {str(path)!r}")
        if not path.is_file():
            raise ValueError(f"{name}: mesh file {str(path)!r} does not exist")
        try:
            source = trimesh.load(path)
        except Exception as exc:  # trimesh raises many types for unreadable files; report them uniformly
            raise ValueError(f"{name}: trimesh cannot read {str(path)!r}: {exc}") from exc
        name = f"{name} ({path.name})"
    if isinstance(source, trimesh.Scene):
        meshes = [g for g in source.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    elif isinstance(source, trimesh.Trimesh):
        meshes = [source]
    else:
        raise ValueError(f"{name}: expected a triangle mesh (trimesh.Trimesh or Scene), got {type(source).__name__}")
    meshes = [m for m in meshes if len(m.faces) > 0]
    if not meshes:
        raise ValueError(f"{name}: the mesh is empty (no triangles)")
    for i, m in enumerate(meshes):
        if not _usable_faces(m).any():
            where = f"{name} geometry {i}" if len(meshes) > 1 else name
            coords = np.abs(np.asarray(m.vertices, dtype=np.float64))
            finite = coords[np.isfinite(coords)]
            largest = f"{finite.max():.3g}" if finite.size else "none"
            raise ValueError(f"{where}: expected finite vertex coordinates of magnitude at most {MAX_COORDINATE:g}, "
                             f"got a NaN, Inf or larger coordinate in every face (largest finite: {largest})")
    return meshes


def _usable_faces(mesh: trimesh.Trimesh) -> np.ndarray:
    """``(F,)`` bool: the faces whose three vertices are finite and within :data:`MAX_COORDINATE`."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # NaN compares False: it is what is being looked for
        good = (np.abs(vertices) <= MAX_COORDINATE).all(axis=1)
    return good[np.asarray(mesh.faces)].all(axis=1)


def _drop_unusable_faces(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh, np.ndarray | None]:
    """``mesh`` without faces that have an unusable vertex, and the original index of every face kept.

    One such face would otherwise hide the whole mesh with Embree (it scales the mesh by its NaN bounding box)
    and break the numpy intersector's bounding boxes, so both backends get the same cleaned mesh. ``None``
    means nothing was dropped and ``mesh`` is the caller's own object (its cached intersector is reused).
    """
    usable = _usable_faces(mesh)
    if usable.all():
        return mesh, None
    kept = np.flatnonzero(usable)
    warnings.warn(f"{name}: dropped {len(usable) - len(kept)} of {len(usable)} faces with a vertex that is not "
                  f"finite or beyond {MAX_COORDINATE:g} in magnitude (face_index still counts every face)",
                  RuntimeWarning, stacklevel=4)
    clean = mesh.copy()
    clean.update_faces(usable)
    clean.remove_unreferenced_vertices()  # the bounding box (Embree's scaling) must not see the dropped vertices
    return clean, kept


def _srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """``(N, 3)`` sRGB in [0, 1] to linear, with kornia's transfer function."""
    t = torch.from_numpy(np.ascontiguousarray(rgb.T, dtype=np.float64))[None, :, :, None]
    return rgb_to_linear_rgb(t)[0, :, :, 0].T.numpy()


class _Colour:
    """The diffuse colour a mesh carries (vertex, face or UV-texture colours), evaluated at ray hits."""

    def __init__(self, mesh: trimesh.Trimesh) -> None:
        self.kind: str | None = None
        vis = mesh.visual
        kind = getattr(vis, "kind", None)
        if kind == "texture":
            mat = getattr(vis, "material", None)
            image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
            if getattr(vis, "uv", None) is not None and image is not None:
                self.kind, self.uv, self.image = "texture", np.asarray(vis.uv, dtype=np.float64), image
                self.faces = np.asarray(mesh.faces)
            elif mat is not None:
                self.kind = "constant"
                factor = getattr(mat, "baseColorFactor", None)
                colour = np.asarray((mat.main_color if factor is None else factor)[:3], dtype=np.float64)[None] / 255.0
                # glTF defines baseColorFactor as linear (only its textures are sRGB); other materials' colours, like
                # vertex colours, are 8-bit sRGB
                self.value = colour if factor is not None else _srgb_to_linear(colour)
        elif kind == "vertex":
            self.kind = "vertex"
            self.value = _srgb_to_linear(np.asarray(vis.vertex_colors[:, :3], dtype=np.float64) / 255.0)
            self.faces = np.asarray(mesh.faces)
        elif kind == "face":
            self.kind = "face"
            self.value = _srgb_to_linear(np.asarray(vis.face_colors[:, :3], dtype=np.float64) / 255.0)

    def __call__(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray | None:
        """Linear RGB ``(n, 3)`` at hits on local faces ``face`` with barycentric coordinates ``bary``."""
        if self.kind == "vertex":
            return np.einsum("nk,nkc->nc", bary, self.value[self.faces[face]])
        if self.kind == "face":
            return self.value[face]
        if self.kind == "constant":
            return np.broadcast_to(self.value, (len(face), 3))
        if self.kind == "texture":
            uv = np.einsum("nk,nkc->nc", bary, self.uv[self.faces[face]])
            rgba = _trimesh().visual.uv_to_interpolated_color(uv, self.image)
            return _srgb_to_linear(np.asarray(rgba[:, :3], dtype=np.float64) / 255.0)
        return None


class _PackedScene:
    """The meshes of one scene packed into one triangle soup for one ray-casting structure."""

    def __init__(self, groups: list[list[trimesh.Trimesh]], normals: Sequence[str], backend: str) -> None:
        trimesh = _trimesh()
        meshes = [m for g in groups for m in g]
        self.group_of_mesh = np.array([i for i, g in enumerate(groups) for _ in g], dtype=np.int64)
        cleaned = [_drop_unusable_faces(m, f"meshes[{g}]") for m, g in zip(meshes, self.group_of_mesh)]
        # face_index reports faces of the meshes as given: kept face (cleaned numbering) -> original face.
        self.original_face: np.ndarray | None = None
        if any(kept is not None for _, kept in cleaned):
            offsets = np.cumsum([0] + [len(m.faces) for m in meshes])
            self.original_face = np.concatenate([o + (np.arange(len(m.faces)) if kept is None else kept)
                                                 for (m, kept), o in zip(cleaned, offsets)])
        meshes = [m for m, _ in cleaned]
        self.face_offset = np.cumsum([0] + [len(m.faces) for m in meshes])
        self.vertex_offset = np.cumsum([0] + [len(m.vertices) for m in meshes])
        self.colours = [_Colour(m) for m in meshes]
        self.has_colour = any(c.kind is not None for c in self.colours)
        self.faces = np.concatenate([np.asarray(m.faces) + o for m, o in zip(meshes, self.vertex_offset)])
        self.vertices = np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in meshes])
        self.face_normals = np.concatenate([m.face_normals for m in meshes])
        # (F, 3, 3): the normal at each corner of each face, interpolated across the face at the hits.
        self.corner_normals = np.concatenate([_corner_normals(m, normals[g]) for m, g in zip(meshes,
                                                                                             self.group_of_mesh)])
        # (intersector, face offset) pairs. Embree gets all meshes in one structure. trimesh's numpy intersector
        # gathers candidate triangles along each ray's bounding box, so it runs far faster mesh by mesh (a large
        # ground plane next to a small detailed object would otherwise make every ray test the object).
        if backend == "numpy" or (backend == "auto" and not trimesh.ray.has_embree) or len(meshes) == 1:
            # A single mesh is the caller's own object, so trimesh's cached intersector is reused.
            self.parts = [(_intersector(m, backend), o) for m, o in zip(meshes, self.face_offset)]
        else:
            soup = trimesh.Trimesh(self.vertices, self.faces, process=False)
            self.parts = [(_intersector(soup, backend), 0)]

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Ray cast ``n`` rays; return per-ray arrays (float64 geometry, -1 ids where nothing was hit).

        ``normal`` faces the rays' side of the surface: it is flipped where the hit face is seen from behind.
        """
        trimesh = _trimesh()
        n = len(origins)
        best = np.full(n, np.inf)
        loc = np.zeros((n, 3))
        tri = np.full(n, -1, dtype=np.int64)
        for intersector, offset in self.parts:
            p_loc, p_ray, p_tri = intersector.intersects_location(origins, directions, multiple_hits=False)
            # trimesh's numpy intersector reports no hits as a (0,) array, not (0, 3).
            p_loc = np.asarray(p_loc, dtype=np.float64).reshape(-1, 3)
            dist = np.einsum("nc,nc->n", p_loc - origins[p_ray], directions[p_ray])
            # First hit per ray: a backend may report a ray twice, and parts compete for the nearest.
            if len(p_ray) > 1 and not bool(np.all(p_ray[1:] > p_ray[:-1])):
                order = np.lexsort((dist, p_ray))
                p_ray, keep = np.unique(p_ray[order], return_index=True)
                keep = order[keep]
            else:
                keep = np.arange(len(p_ray))
            closer = dist[keep] < best[p_ray]
            sel, keep = p_ray[closer], keep[closer]
            best[sel], loc[sel], tri[sel] = dist[keep], p_loc[keep], p_tri[keep] + offset
        ray = np.flatnonzero(tri >= 0)
        loc, tri = loc[ray], tri[ray]
        out = {
            "position": np.zeros((n, 3)), "normal": np.zeros((n, 3)), "bary": np.zeros((n, 3)),
            "face": np.full(n, -1, dtype=np.int64), "group": np.full(n, -1, dtype=np.int64),
            "colour": np.ones((n, 3)),
        }
        if len(ray) == 0:
            return out
        corners = self.vertices[self.faces[tri]]
        bary = trimesh.triangles.points_to_barycentric(corners, loc)
        mesh_of_face = np.searchsorted(self.face_offset, tri, side="right") - 1
        smooth = np.einsum("nk,nkc->nc", bary, self.corner_normals[tri])
        length = np.linalg.norm(smooth, axis=1, keepdims=True)
        # Where interpolated corner normals cancel out (degenerate smoothing) the face normal stands in.
        normal = np.where(length < 1e-8, self.face_normals[tri], smooth / np.maximum(length, 1e-12))
        # Face the side of the surface the ray comes from: an open mesh seen from behind is lit on the side seen.
        # The hit face decides, not the interpolated normal, which on a closed mesh can lean slightly away from
        # the ray near a silhouette (or across a coarse face): flipping it there would turn it inside the mesh.
        behind = np.einsum("nc,nc->n", self.face_normals[tri], directions[ray]) > 0
        normal = np.where(behind[:, None], -normal, normal)
        out["position"][ray] = loc
        out["normal"][ray] = normal
        out["bary"][ray] = bary
        out["face"][ray] = tri if self.original_face is None else self.original_face[tri]
        out["group"][ray] = self.group_of_mesh[mesh_of_face]
        if self.has_colour:
            for i, colour in enumerate(self.colours):
                sel = mesh_of_face == i
                if colour.kind is None or not sel.any():
                    continue
                out["colour"][ray[sel]] = colour(tri[sel] - self.face_offset[i], bary[sel])
        return out


def _corner_normals(mesh: trimesh.Trimesh, mode: str) -> np.ndarray:
    """``(F, 3, 3)`` normals at the face corners for ``normals=mode``."""
    faces = np.asarray(mesh.faces)
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
    if mode == "flat":
        return np.repeat(face_normals[:, None], 3, axis=1)
    if mode == "smooth":
        return np.asarray(mesh.vertex_normals, dtype=np.float64)[faces]
    # "auto": at each corner, the area-weighted mean of the normals of the faces around that vertex that lie
    # within the crease angle of this face's normal, so box edges stay sharp and curved surfaces smooth.
    incident = np.asarray(mesh.vertex_faces)[faces]  # (F, 3, K), -1 padded
    valid = incident >= 0
    neighbour = face_normals[incident.clip(0)]  # (F, 3, K, 3)
    close = np.einsum("fc,fjkc->fjk", face_normals, neighbour) >= np.cos(np.radians(CREASE_DEGREES))
    weight = np.where(valid & close, np.asarray(mesh.area_faces)[incident.clip(0)], 0.0)
    total = np.einsum("fjk,fjkc->fjc", weight, neighbour)
    length = np.linalg.norm(total, axis=-1, keepdims=True)
    return np.where(length > 0, total / np.maximum(length, 1e-300), face_normals[:, None])


def _intersector(geometry: trimesh.Trimesh, backend: str):
    trimesh = _trimesh()
    if backend == "numpy":
        return trimesh.ray.ray_triangle.RayMeshIntersector(geometry)
    # ``geometry.ray`` is trimesh's cached intersector: Embree when embreex is importable.
    ray = geometry.ray
    is_embree = type(ray).__module__.endswith("ray_pyembree")
    if backend == "embree" and not is_embree:  # pragma: no cover - embreex is importable whenever has_embree
        from trimesh.ray.ray_pyembree import RayMeshIntersector
        return RayMeshIntersector(geometry)
    return ray


def _check_backend(backend: str) -> str:
    """:func:`torchphong._checks.check_backend` against the backends of this installation."""
    return check_backend(backend, BACKENDS, backend == "embree" and _trimesh().ray.has_embree)


def _per_group(value: Any, name: str, count: int) -> list:
    if isinstance(value, (list, tuple)):
        if len(value) != count:
            raise ValueError(f"{name}: expected one entry per mesh source ({count}), got {len(value)}")
        return list(value)
    return [value] * count


def _material_value(value: Any, name: str, channels: int, dtype: torch.dtype, device) -> Tensor:
    """A per-mesh material constant as a ``(channels,)`` tensor (gradients flow to a tensor given)."""
    check_mesh_material_value(value, name, channels)
    if isinstance(value, Tensor):
        return value.to(dtype=dtype, device=device).reshape(-1).expand(channels)
    return torch.full((channels,), float(value), dtype=dtype, device=device)


def _material_maps(materials: list[Material], group: Tensor, colour: Tensor | None, mask: Tensor) -> Material:
    """Per-pixel material maps from one material per group, indexed by ``group`` ``(B, H, W)``."""
    dtype, device = mask.dtype, mask.device
    fields = [("ambient", 3), ("diffuse", 3), ("specular", 3), ("shininess", 1)]
    if any(m.emission is not None for m in materials):
        fields.append(("emission", 3))
    # One (K, C) table of every field, gathered once: the per-pixel lookup is the costly part at 512x512.
    table = torch.stack([torch.cat([_material_value(getattr(m, f) if getattr(m, f) is not None else 0.0,
                                                    f"materials[{i}].{f}", c, dtype, device) for f, c in fields])
                         for i, m in enumerate(materials)])
    maps = table[group.clamp_min(0)].permute(0, 3, 1, 2) * mask  # (B, C, H, W), 0 on background
    out = dict(zip([f for f, _ in fields], maps.split([c for _, c in fields], dim=1)))
    if colour is not None:
        out["diffuse"] = out["diffuse"] * colour
    return Material(**out)


def _scene_groups(meshes: Any, batch: int) -> list[list[list[trimesh.Trimesh]]]:
    """Scenes (each a list of groups of meshes): one shared scene, or one per batch element."""
    per_scene = isinstance(meshes, (list, tuple)) and len(meshes) > 0 and all(
        isinstance(s, (list, tuple)) for s in meshes)
    if not per_scene:
        return [_load_groups(meshes)]
    if len(meshes) not in (1, batch):
        raise ValueError(f"meshes: expected one scene or one per camera ({batch}), got {len(meshes)} scenes")
    scenes = [_load_groups(s) for s in meshes]
    if len({len(s) for s in scenes}) != 1:
        raise ValueError(f"meshes: every scene needs the same number of mesh sources (materials are per source), "
                         f"got {[len(s) for s in scenes]}")
    return scenes


def from_mesh(
    meshes: Any,
    camera: PinholeCamera,
    *,
    materials: Material | Sequence[Material] | None = None,
    normals: str | Sequence[str] = "smooth",
    colors: bool = True,
    backend: str = "auto",
    progress: bool = False,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> GBuffer:
    r"""Ray cast triangle meshes into a batched :class:`GBuffer`, one image per camera.

    One ray per pixel centre (kornia's convention: pixel ``(u, v)`` at integer ``(u, v)``) from each camera
    centre; the first hit gives the pixel's surface. Geometry is computed in float64 (Embree finds the triangle
    in float32; the hit point is then intersected with that triangle's plane in float64) and cast to ``dtype``.

    Args:
        meshes: the scene: a mesh file path (anything ``trimesh.load`` reads: OBJ, PLY, GLB, STL, ...), a
            ``trimesh.Trimesh``, a ``trimesh.Scene``, or a sequence of those (the *mesh sources*). A sequence of
            such sequences is one scene per camera (all with the same number of sources). World frame.
        camera: kornia ``PinholeCamera`` with ``B`` cameras sharing one image size ``(H, W)`` (see
            :mod:`torchphong.camera` for look-at and pose constructors).
        materials: one :class:`~torchphong.Material` for every source, or one per source; each field a float,
            a 0-d tensor or a ``(3,)`` tensor (gradients reach tensors given). Default: ambient 0.1, diffuse 0.8,
            specular 0.3, shininess 32.
        normals: ``"smooth"`` (vertex normals, ``mesh.vertex_normals``, interpolated with barycentric weights
            and renormalised), ``"flat"`` (face normals) or ``"auto"`` (smooth across edges whose faces meet at
            less than 30 degrees, sharp at the others: curved surfaces and boxes alike); one for all sources or
            one per source.
        colors: multiply the diffuse constant by the colour the mesh carries where it has one: vertex colours
            (interpolated), face colours, or a UV-mapped texture (bilinear), sRGB converted to linear with kornia.
        backend: ``"embree"`` (``embreex``, the ``[fast]`` extra), ``"numpy"`` (trimesh's pure-numpy
            intersector: no extra dependency, much slower on large images) or ``"auto"`` (Embree when available).
        progress: show a progress bar (tqdm) over the batch.
        device: device of the result; default the camera's.
        dtype: floating point dtype of the result.

    Returns:
        A :class:`GBuffer` with ``(B, 3, H, W)`` ``position`` (world frame) and unit ``normal`` (on the side
        the camera sees: flipped where the hit face is seen from behind, so outward for a closed mesh seen from
        outside and toward the camera on an open one; 0 on background), ``(B, 1, H, W)`` bool ``mask``, ``depth``
        (camera-frame z, 0 on background), int64 ``face_index`` (index into the scene's faces, sources
        concatenated in order; -1 on background) and ``material_id`` (index of the mesh source; -1 on
        background), ``(B, 3, H, W)`` ``barycentric``, and per-pixel ``material`` maps (0 on background).
        A camera that sees nothing gives an empty mask, not an error.

    Raises:
        ValueError: a missing or unreadable file, a folder, an empty mesh or one without a usable face (see the
            note), a zero-size image, a non-positive focal length, non-finite or non-rigid extrinsics (see
            :func:`~torchphong.camera.check_camera`), an unknown backend or normals mode, or a material list of
            the wrong length.

    Note:
        Faces with a vertex that is NaN, Inf or beyond ``MAX_COORDINATE`` (1e18: float32 ray casting and
        shading square lengths) are dropped with a ``RuntimeWarning``, the same for both backends (one NaN
        vertex would otherwise hide the whole mesh from Embree); ``face_index`` still counts the faces as given.

    Note:
        Ray casting is not differentiable: geometry and camera carry no gradient (the material maps do). For a
        differentiable path from geometry, render depth with this function and pass it through
        :func:`from_depth`, or bring a differentiable rasterizer's G-buffer.

    Example:
        >>> import trimesh
        >>> from torchphong.camera import look_at
        >>> cam = look_at((0.0, 0.0, 4.0), height=32, width=32)
        >>> g = from_mesh(trimesh.creation.icosphere(), cam)
        >>> g.normal.shape, bool(g.mask[0, 0, 16, 16]), bool(g.mask[0, 0, 0, 0])
        (torch.Size([1, 3, 32, 32]), True, False)
    """
    height, width = check_camera(camera)
    _check_backend(backend)
    batch = camera.batch_size
    scenes = _scene_groups(meshes, batch)
    count = len(scenes[0])
    normals_list = _per_group(normals, "normals", count)
    check_choices(normals_list, "normals", NORMALS)
    mats = _per_group(DEFAULT_MATERIAL if materials is None else materials, "materials", count)
    check_materials(mats, Material)
    device = camera.device() if device is None else torch.device(device)
    # Validate the material constants before the ray casting, so bad input fails fast.
    for i, m in enumerate(mats):
        for field, ch in (("ambient", 3), ("diffuse", 3), ("specular", 3), ("shininess", 1), ("emission", 3)):
            if getattr(m, field) is not None:
                _material_value(getattr(m, field), f"materials[{i}].{field}", ch, dtype, device)

    packed = [_PackedScene(s, normals_list, backend) for s in scenes]

    # Rays through the pixel centres, with kornia's unprojection, in float64.
    cam64 = PinholeCamera(camera.intrinsics.detach().double(), camera.extrinsics.detach().double(),
                          camera.height, camera.width)
    uv = create_meshgrid(height, width, normalized_coordinates=False, dtype=torch.float64)
    uv = uv.reshape(1, -1, 2).expand(batch, -1, -1)
    far = cam64.unproject(uv, torch.ones(batch, height * width, 1, dtype=torch.float64))
    origin = camera_position(cam64)
    forward = cam64.rotation_matrix[:, 2]  # the camera's z axis in world coordinates
    directions = (far - origin[:, None]).numpy()
    origins = origin.numpy()

    steps = range(batch)
    if progress and batch > 1:
        from tqdm.auto import tqdm
        steps = tqdm(steps, desc="ray casting", unit="view")
    hits = []
    for b in steps:
        scene = packed[b if len(packed) > 1 else 0]
        o = np.broadcast_to(origins[b], directions[b].shape)
        hits.append(scene.cast(o, directions[b]))

    def stack(key: str) -> np.ndarray:
        return np.stack([h[key] for h in hits]).reshape(batch, height, width, -1)

    def image(a: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2).to(device)

    group = image(stack("group"))
    mask = group >= 0
    position = image(stack("position"))
    depth = ((position - origin.to(device)[:, :, None, None]) * forward.to(device)[:, :, None, None]).sum(1,
                                                                                                        True)
    depth = torch.where(mask, depth, torch.zeros_like(depth))
    fmask = mask.to(dtype)
    colour = image(stack("colour")).to(dtype) if any(p.has_colour for p in packed) and colors else None
    return GBuffer(
        position=position.to(dtype),
        normal=image(stack("normal")).to(dtype),
        mask=mask,
        depth=depth.to(dtype),
        face_index=image(stack("face")),
        material_id=group,
        material=_material_maps(mats, group[:, 0], colour, fmask),
        barycentric=image(stack("bary")).to(dtype),
    )

