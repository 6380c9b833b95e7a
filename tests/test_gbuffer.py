"""G-buffer sources: from_mesh (trimesh ray casting), from_depth (kornia depth geometry), cameras, default scene.

References are written plainly here in float64 numpy: pinhole rays, ray-sphere and ray-plane intersections in
closed form, and trimesh's own closest-point query for "the hit lies on the mesh".
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import trimesh
from conftest import random_lights
from kornia.geometry.camera import PinholeCamera
from PIL import Image
from reference import reference_shade

import torchphong as tp
from torchphong.camera import camera_position, check_camera, from_pose, look_at
from torchphong.gbuffer import available_backends, from_depth, from_mesh, load_meshes
from torchphong.scene import default_scene

BACKENDS = available_backends()


# ---------------------------------------------------------------------------------------------------- references


def pinhole_rays(h: int, w: int, f: float, rot: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` world ray directions (camera z = 1) for pixel centres at integer (u, v), cx = (W-1)/2."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    cam = np.stack([(u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f, np.ones_like(u)], -1)
    return cam @ rot  # rows of rot are the camera axes: world = R^T cam


# The camera of the sphere tests: at (0, 0, 4) looking at the origin, +y up. OpenCV axes in world coordinates:
# right = +x, down = -y, forward = -z.
EYE = np.array([0.0, 0.0, 4.0])
ROT = np.diag([1.0, -1.0, -1.0])


def sphere_camera(h=48, w=64, fov=40.0, dtype=torch.float64):
    return look_at(tuple(EYE), height=h, width=w, fov_degrees=fov, dtype=dtype), 0.5 * h / math.tan(
        math.radians(fov) / 2)


def analytic_sphere(h, w, f, radius=1.0):
    """Closed-form hits of the pixel rays on the sphere |x| = radius: (mask, t along the z=1 ray)."""
    d = pinhole_rays(h, w, f, ROT)
    a = (d * d).sum(-1)
    b = (d * EYE).sum(-1)
    c = EYE @ EYE - radius**2
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / a
    return disc > 0, t, d


def edge_band(mask: np.ndarray) -> np.ndarray:
    """Pixels with a 4-neighbour of the other value: the one-pixel edge of a silhouette."""
    p = np.pad(mask, 1, mode="edge")
    neighbours = [p[:-2, 1:-1], p[2:, 1:-1], p[1:-1, :-2], p[1:-1, 2:]]
    return np.any([n != mask for n in neighbours], axis=0)


def erode(mask: torch.Tensor, r: int) -> torch.Tensor:
    return -F.max_pool2d(-mask.double(), 2 * r + 1, 1, r) > 0.5


# ---------------------------------------------------------------------------------------------------- from_mesh


class TestFromMesh:
    @pytest.mark.parametrize("backend", BACKENDS)
    def test_smoke(self, backend):
        cam, _ = sphere_camera(16, 20)
        g = from_mesh(trimesh.creation.icosphere(2), cam, backend=backend, dtype=torch.float32)
        assert isinstance(g, tp.GBuffer)
        assert g.position.shape == g.normal.shape == g.barycentric.shape == (1, 3, 16, 20)
        assert g.mask.shape == g.depth.shape == g.face_index.shape == g.material_id.shape == (1, 1, 16, 20)
        assert g.position.dtype == g.normal.dtype == g.depth.dtype == torch.float32
        assert g.mask.dtype == torch.bool and g.face_index.dtype == g.material_id.dtype == torch.int64
        assert g.material.diffuse.shape == (1, 3, 16, 20) and g.material.shininess.shape == (1, 1, 16, 20)
        assert bool(g.mask.any()) and not bool(g.mask.all())
        bg = ~g.mask[:, 0]
        assert bool((g.face_index[:, 0][bg] == -1).all()) and bool((g.material_id[:, 0][bg] == -1).all())
        assert float(g.normal.abs().sum(1)[bg].max()) == 0 and float(g.depth[:, 0][bg].abs().max()) == 0

    def test_device(self, device):
        cam, _ = sphere_camera(8, 8)
        g = from_mesh(trimesh.creation.icosphere(1), cam, device=device)
        for t in (g.position, g.normal, g.mask, g.depth, g.face_index, g.material_id, g.material.diffuse):
            assert t.device.type == device.type
        lights = tp.Lights.point(torch.tensor([[[1.0, 2.0, 3.0]]], device=device), torch.ones(1, 1, 3, device=device),
                                 torch.ones(1, 1, 3, device=device))
        eye = camera_position(cam).float().to(device)
        image = g.shade(eye, lights)
        assert image.device.type == device.type
        # and the values on the device are the shading of this G-buffer (float32 against the float64 reference)
        ref = reference_shade(g.normal.cpu(), g.position.cpu(), eye.cpu(), lights.to(device="cpu"),
                              g.material.to(device="cpu"), mask=g.mask.cpu())
        assert bool(g.mask.any())
        np.testing.assert_allclose(image.cpu().numpy(), ref, rtol=0, atol=5e-7)  # measured on CPU: 1.0e-7

    @pytest.mark.parametrize("b,h,w", [(1, 7, 9), (3, 10, 6)])
    def test_cardinality(self, b, h, w):
        eyes = torch.tensor([[0.0, 0.0, 4.0], [0.0, 3.0, 3.0], [3.0, 0.0, 3.0]])[:b]
        cam = look_at(eyes, height=h, width=w)
        scene = [trimesh.creation.icosphere(1), trimesh.creation.box()]
        g = from_mesh(scene, cam)
        assert g.shape == (b, h, w)
        assert g.position.shape == (b, 3, h, w) and g.mask.shape == (b, 1, h, w)
        assert g.material.specular.shape == (b, 3, h, w)
        # batch element k is the G-buffer of camera k alone
        for k in range(b):
            one = from_mesh(scene, look_at(eyes[k:k + 1], height=h, width=w))
            assert bool(one.mask.any())
            for name in ("position", "normal", "mask", "depth", "face_index", "material_id"):
                assert torch.equal(getattr(g, name)[k:k + 1], getattr(one, name)), (k, name)
            assert torch.equal(g.material.specular[k:k + 1], one.material.specular)

    def test_backends_agree(self):
        if "embree" not in BACKENDS:
            pytest.skip("embreex is not installed (the [fast] extra)")
        cam, _ = sphere_camera(24, 30)
        scene = [trimesh.creation.icosphere(2), trimesh.creation.box(extents=(4, 0.2, 4)).apply_translation(
            (0, -1.2, 0))]
        a = from_mesh(scene, cam, backend="embree", dtype=torch.float64)
        b = from_mesh(scene, cam, backend="numpy", dtype=torch.float64)
        assert torch.equal(a.mask, b.mask) and torch.equal(a.face_index, b.face_index)
        # measured: 1.3e-15 (position), 1.1e-15 (normal)
        torch.testing.assert_close(a.position, b.position, rtol=0, atol=1e-14)
        torch.testing.assert_close(a.normal, b.normal, rtol=0, atol=1e-14)

    def test_embree_missing(self, monkeypatch):
        monkeypatch.setattr(trimesh.ray, "has_embree", False)
        cam, _ = sphere_camera(8, 8)
        with pytest.raises(ValueError, match="embreex"):
            from_mesh(trimesh.creation.icosphere(1), cam, backend="embree")
        assert available_backends() == ("numpy",)
        assert bool(from_mesh(trimesh.creation.icosphere(1), cam, backend="auto").mask.any())

    @pytest.mark.parametrize("backend", BACKENDS)
    def test_unit_sphere(self, backend):
        """Accuracy against the exact sphere: a unit icosphere (4 subdivisions) seen from (0, 0, 4)."""
        h, w = 40, 48
        cam, f = sphere_camera(h, w)
        mesh = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        g = from_mesh(mesh, cam, backend=backend, dtype=torch.float64)
        mask = g.mask[0, 0].numpy()
        ref_mask, t_ref, _ = analytic_sphere(h, w, f)
        # silhouette: equal except on the analytic one-pixel edge
        differ = mask != ref_mask
        assert differ.sum() < 0.1 * ref_mask.sum()
        assert not (differ & ~edge_band(ref_mask)).any()
        # position: on the mesh (trimesh's own closest point), so within the icosphere's deviation of the sphere
        p = g.position[0].permute(1, 2, 0).numpy()[mask]
        _, dist, _ = trimesh.proximity.closest_point(mesh, p)
        assert dist.max() < 1e-5
        assert np.abs(np.linalg.norm(p, axis=1) - 1).max() < 2e-3
        # depth: camera z, and close to the closed-form intersection
        assert np.allclose(g.depth[0, 0].numpy()[mask], EYE[2] - p[:, 2], atol=1e-12)
        # along the ray, a radial deviation of 2e-3 grows as 1 / cos(incidence): compare where cos > 0.3
        _, _, rays = analytic_sphere(h, w, f)
        hit = EYE + rays * t_ref[..., None]
        cos = -(hit * rays).sum(-1) / np.linalg.norm(rays, axis=-1)
        both = mask & ref_mask & (cos > 0.3)
        assert np.abs(g.depth[0, 0].numpy()[both] - t_ref[both]).max() < 2e-3 / 0.3
        # smooth normals: within 0.5 degrees (mean) of the analytic sphere normal there
        n = g.normal[0].permute(1, 2, 0).numpy()[mask]
        ref_n = p / np.linalg.norm(p, axis=1, keepdims=True)
        angle = np.degrees(np.arccos(np.clip((n * ref_n).sum(1), -1, 1)))
        assert angle.mean() < 0.5 and np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-12)
        # barycentric weights reproduce the hit from the face's corners
        bary = g.barycentric[0].permute(1, 2, 0).numpy()[mask]
        corners = mesh.vertices[mesh.faces[g.face_index[0, 0].numpy()[mask]]]
        assert np.abs(np.einsum("nk,nkc->nc", bary, corners) - p).max() < 1e-9

    def test_flat_normals_are_face_normals(self):
        cam, _ = sphere_camera(20, 20)
        mesh = trimesh.creation.icosphere(1)
        g = from_mesh(mesh, cam, normals="flat", dtype=torch.float64)
        m = g.mask[0, 0]
        ref = torch.from_numpy(mesh.face_normals[g.face_index[0, 0][m].numpy()])
        torch.testing.assert_close(g.normal[0].permute(1, 2, 0)[m], ref, rtol=0, atol=1e-12)
        smooth = from_mesh(mesh, cam, normals="smooth", dtype=torch.float64)
        assert float((smooth.normal - g.normal).abs().max()) > 0.05

    def test_auto_normals_keep_creases(self):
        """"auto": a box keeps its face normals (90 degree edges), a fine sphere gets its smooth normals."""
        cam = look_at((2.0, 2.5, 3.0), height=20, width=20, dtype=torch.float64)
        box = trimesh.creation.box()
        g = from_mesh(box, cam, normals="auto", dtype=torch.float64)
        m = g.mask[0, 0]
        ref = torch.from_numpy(box.face_normals[g.face_index[0, 0][m].numpy()])
        torch.testing.assert_close(g.normal[0].permute(1, 2, 0)[m], ref, rtol=0, atol=1e-12)
        cam, _ = sphere_camera(20, 20)
        sphere = trimesh.creation.icosphere(3)
        auto = from_mesh(sphere, cam, normals="auto", dtype=torch.float64)
        smooth = from_mesh(sphere, cam, normals="smooth", dtype=torch.float64)
        cos = (auto.normal * smooth.normal).sum(1)[auto.mask[:, 0]]
        assert float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).max()) < 0.5

    @pytest.mark.parametrize("backend", BACKENDS)
    @pytest.mark.parametrize("normals", ["flat", "smooth"])
    def test_open_mesh_normals_face_the_camera(self, backend, normals):
        """An open triangle in z = 0 (wound for +z) seen from both sides: the normal faces the camera each time,
        so a one-sided shade lights the side seen with the closed form k_d N.L, as the two-sided shade does."""
        tri = trimesh.Trimesh([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]], [[0, 1, 2]], process=False)
        assert np.allclose(tri.face_normals, [[0.0, 0.0, 1.0]])
        kd = 0.8
        for side in (1.0, -1.0):
            cam = look_at((0.0, 0.0, 3.0 * side), height=12, width=12, dtype=torch.float64)
            g = from_mesh(tri, cam, materials=tp.Material(0.0, kd, 0.0, 1.0), normals=normals, backend=backend,
                          dtype=torch.float64)
            fg = g.mask[0, 0]
            assert int(fg.sum()) > 20
            expected = torch.tensor([0.0, 0.0, side], dtype=torch.float64)[:, None].expand(3, int(fg.sum()))
            assert torch.equal(g.normal[0][:, fg], expected), side
            # a point light on the camera's side of the plane
            light = torch.tensor([[[0.3, -0.2, 2.0 * side]]], dtype=torch.float64)
            lights = tp.Lights.point(light, torch.ones(1, 1, 3, dtype=torch.float64),
                                     torch.zeros(1, 1, 3, dtype=torch.float64))
            eye = camera_position(cam)
            image = g.shade(eye, lights)
            to_light = light[0, 0][:, None] - g.position[0][:, fg]
            closed = kd * side * to_light[2] / to_light.norm(dim=0)
            torch.testing.assert_close(image[0][:, fg], closed.expand(3, -1), rtol=0, atol=1e-14)
            assert torch.equal(image, g.shade(eye, lights, two_sided=True))

    def test_closed_mesh_keeps_its_orientation(self):
        """The hit face decides the flip: smooth normals of a box's large top face lean away from a grazing
        camera (N.V < 0 at many pixels) and must stay outward, not turn into the box."""
        floor = trimesh.creation.box((8.0, 8.0, 0.2))
        cam = look_at((0.5, -4.0, 3.5), (0.0, 0.0, 0.4), (0.0, 0.0, 1.0), height=24, width=32, fov_degrees=50.0,
                      dtype=torch.float64)
        g = from_mesh(floor, cam, normals="smooth", dtype=torch.float64)
        fg = g.mask[0, 0]
        face_normal = torch.from_numpy(floor.face_normals[g.face_index[0, 0][fg].numpy()]).T
        n = g.normal[0][:, fg]
        assert bool(((n * face_normal).sum(0) > 0).all())
        n_dot_v = (n * (camera_position(cam)[0][:, None] - g.position[0][:, fg])).sum(0)
        assert int((n_dot_v < 0).sum()) > 10  # the case this test is about is present

    def test_per_mesh_materials_and_ids(self):
        cam = look_at((0.0, 0.0, 6.0), height=24, width=48, fov_degrees=40, dtype=torch.float64)
        left = trimesh.creation.icosphere(2).apply_translation((-1.2, 0, 0))
        right = trimesh.creation.box().apply_translation((1.2, 0, 0))
        kd = torch.tensor([0.9, 0.1, 0.2], dtype=torch.float64, requires_grad=True)
        mats = [tp.Material(0.1, kd, 0.5, 40.0), tp.Material(0.2, 0.3, 0.0, 2.0, emission=0.05)]
        g = from_mesh([left, right], cam, materials=mats, normals=["smooth", "flat"], dtype=torch.float64)
        ident = g.material_id[0, 0]
        assert set(ident.unique().tolist()) == {-1, 0, 1}
        cols = torch.arange(48).expand(24, 48)
        assert bool((cols[ident == 0] < 24).all()) and bool((cols[ident == 1] >= 24).all())
        on0, on1 = ident == 0, ident == 1
        assert torch.equal(g.material.diffuse[0, :, on0], kd.detach()[:, None].expand(3, int(on0.sum())))
        shininess, emission = g.material.shininess[0, 0], g.material.emission[0]
        assert bool((shininess[on1] == 2.0).all()) and bool((shininess[on0] == 40).all())
        assert bool((emission[:, on1] == 0.05).all()) and bool((emission[:, on0] == 0).all())
        assert float(g.material.diffuse.detach()[0, :, ident < 0].abs().max()) == 0
        # face_index counts the scene's faces with the sources concatenated in order
        assert int(g.face_index[0, 0][on1].min()) >= len(left.faces)
        # the user's tensor receives the gradient: d(sum of the diffuse map)/d kd = pixel count of mesh 0
        g.material.diffuse.sum().backward()
        torch.testing.assert_close(kd.grad, torch.full((3,), float(on0.sum()), dtype=torch.float64))

    def test_gradcheck_material(self):
        cam, _ = sphere_camera(6, 6)
        mesh = trimesh.creation.icosphere(1)

        def fn(kd, alpha):
            g = from_mesh(mesh, cam, materials=tp.Material(0.1, kd, 0.5, alpha), dtype=torch.float64)
            return g.material.diffuse, g.material.shininess

        kd = torch.tensor([0.5, 0.4, 0.3], dtype=torch.float64, requires_grad=True)
        alpha = torch.tensor(10.0, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(fn, (kd, alpha))

    @pytest.mark.parametrize("model", ["phong", "blinn-phong", "phong-fast"])
    def test_shade_matches_reference(self, model):
        """End to end: a mesh G-buffer shaded by the library against the independent float64 reference."""
        cam, _ = sphere_camera(16, 20)
        g = from_mesh(trimesh.creation.icosphere(2), cam, dtype=torch.float64)
        eye = camera_position(cam)
        lights = random_lights(1, 3)
        ambient = torch.tensor([[0.05, 0.06, 0.07]], dtype=torch.float64)
        image = g.shade(eye, lights, ambient_light=ambient, model=model)
        ref = reference_shade(g.normal, g.position, eye, lights, g.material, ambient_light=ambient, mask=g.mask,
                              model=model)
        assert int(g.mask.sum()) > 50 and ref.max() > 1.0  # lit foreground, with highlights
        # measured: 3.6e-15 (max abs) for each model
        np.testing.assert_allclose(image.numpy(), ref, rtol=0, atol=2e-14)

    def test_shade_accepts_gbuffer(self):
        cam, _ = sphere_camera(12, 12, dtype=torch.float32)
        g = from_mesh(trimesh.creation.icosphere(2), cam)
        lights = tp.Lights.point(torch.tensor([[[1.0, 2.0, 3.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        eye = camera_position(cam)
        a = tp.shade(**g, camera_position=eye, lights=lights)
        b = g.shade(eye, lights)
        assert torch.equal(a, b) and bool(a[:, :, g.mask[0, 0]].gt(0).any())
        assert float(a[:, :, ~g.mask[0, 0]].abs().max()) == 0

    def test_face_and_vertex_colours(self):
        cam = look_at((0.0, 0.0, 3.0), height=16, width=16, fov_degrees=30, dtype=torch.float64)
        quad = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]],
                               process=False)
        quad.visual.face_colors = [[255, 0, 0, 255], [0, 128, 255, 255]]
        g = from_mesh(quad, cam, materials=tp.Material(0.1, 0.5, 0.0, 1.0), dtype=torch.float64)
        srgb_to_lin = lambda c: ((c / 255 + 0.055) / 1.055) ** 2.4 if c / 255 > 0.04045 else c / 255 / 12.92  # noqa: E731
        ref = torch.tensor([[srgb_to_lin(c) for c in (255, 0, 0)], [srgb_to_lin(c) for c in (0, 128, 255)]],
                           dtype=torch.float64) * 0.5
        fi = g.face_index[0, 0]
        for face in (0, 1):
            got = g.material.diffuse[0].permute(1, 2, 0)[fi == face]
            torch.testing.assert_close(got, ref[face].expand_as(got), rtol=0, atol=1e-14)  # measured: 0
        # vertex colours: barycentric interpolation of the (linear) corner colours
        quad.visual = trimesh.visual.ColorVisuals(quad, vertex_colors=[[255, 0, 0, 255], [0, 255, 0, 255],
                                                                      [0, 0, 255, 255], [255, 255, 255, 255]])
        g = from_mesh(quad, cam, materials=tp.Material(0.1, 1.0, 0.0, 1.0), colors=True, dtype=torch.float64)
        m = g.mask[0, 0]
        bary = g.barycentric[0].permute(1, 2, 0)[m]
        corners = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=torch.float64)
        ref = torch.einsum("nk,nkc->nc", bary, corners[torch.from_numpy(quad.faces)[g.face_index[0, 0][m]]])
        torch.testing.assert_close(g.material.diffuse[0].permute(1, 2, 0)[m], ref, rtol=0, atol=1e-12)
        plain = from_mesh(quad, cam, materials=tp.Material(0.1, 1.0, 0.0, 1.0), colors=False)
        assert bool((plain.material.diffuse[0, :, m] == 1).all())

    def test_uv_texture(self):
        """A texture of four solid 4x4 blocks on a quad facing the camera: each quarter gets its block's colour."""
        blocks = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 0]]], dtype=np.uint8)
        texels = blocks.repeat(4, axis=0).repeat(4, axis=1)  # (8, 8, 3), row 0 at the top (v = 1)
        quad = trimesh.Trimesh([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2], [0, 2, 3]],
                               process=False)
        uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        quad.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texels))
        cam = look_at((0.0, 0.0, 6.0), height=32, width=32, fov_degrees=20, dtype=torch.float64)
        g = from_mesh(quad, cam, materials=tp.Material(0.0, 1.0, 0.0, 1.0), dtype=torch.float64)
        kd = g.material.diffuse[0]
        f = float(cam.fx)
        for (by, bx), _ in np.ndenumerate(blocks[..., 0]):
            # centre of block (by, bx): x = -0.5 or 0.5, y = 0.5 or -0.5 on the quad, projected by hand
            x, y = (-0.5, 0.5)[bx], (0.5, -0.5)[by]
            col, row = round(15.5 + f * x / 6.0), round(15.5 - f * y / 6.0)
            ref = torch.tensor(blocks[by, bx] / 255.0, dtype=torch.float64)  # 0 and 1 are sRGB fixed points
            torch.testing.assert_close(kd[:, row, col], ref, rtol=0, atol=1e-12)

    @pytest.mark.parametrize("factor", [(0.5, 0.25, 1.0), (0.2, 0.6, 0.9)])
    def test_gltf_base_colour_factor_is_linear(self, factor, tmp_path):
        """glTF's ``baseColorFactor`` is linear (its textures are sRGB): k_d = the material's k_d x the factor, as
        trimesh stores it (8 bits), with no sRGB decoding; the same survives a .glb file."""
        from trimesh.visual.material import PBRMaterial

        box = trimesh.creation.box()
        box.visual = trimesh.visual.TextureVisuals(material=PBRMaterial(baseColorFactor=[*factor, 1.0]))
        cam = look_at((0.0, 0.0, 5.0), height=16, width=16, dtype=torch.float64)
        ref = torch.tensor([round(255 * c) / 255 for c in factor], dtype=torch.float64) * 0.8
        g = from_mesh(box, cam, materials=tp.Material(0.1, 0.8, 0.0, 1.0), dtype=torch.float64)
        torch.testing.assert_close(g.material.diffuse[0, :, 8, 8], ref, rtol=0, atol=1e-12)
        box.export(tmp_path / "box.glb")
        g = from_mesh(load_meshes([tmp_path / "box.glb"]), cam, materials=tp.Material(0.1, 0.8, 0.0, 1.0),
                      dtype=torch.float64)
        torch.testing.assert_close(g.material.diffuse[0, :, 8, 8], ref, rtol=0, atol=1e-12)

    def test_scenes_per_camera(self):
        cam = look_at(torch.tensor([[0.0, 0.0, 4.0], [0.0, 0.0, 4.0]]), height=12, width=12)
        g = from_mesh([[trimesh.creation.icosphere(1)], [trimesh.creation.box(extents=(0.6, 0.6, 0.6))]], cam)
        assert int(g.mask[0].sum()) > 3 * int(g.mask[1].sum()) > 0

    @pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb"])
    def test_mesh_files(self, tmp_path, ext):
        mesh = trimesh.creation.icosphere(2)
        path = tmp_path / f"sphere.{ext}"
        mesh.export(path)
        cam, _ = sphere_camera(16, 16)
        ref = from_mesh(mesh, cam)
        g = from_mesh(str(path), cam)
        assert torch.equal(g.mask, ref.mask)
        torch.testing.assert_close(g.position, ref.position, rtol=0, atol=1e-6)  # measured: 2.1e-7 (stl)
        assert len(load_meshes(path)) == 1

    def test_empty_view_is_valid(self):
        cam = look_at((0.0, 0.0, 4.0), (0.0, 0.0, 8.0), height=10, width=10)  # looking away from the sphere
        g = from_mesh(trimesh.creation.icosphere(1), cam)
        assert not bool(g.mask.any()) and bool((g.material_id == -1).all())
        assert float(g.position.abs().max()) == 0

    def test_exception(self, tmp_path):
        cam, _ = sphere_camera(8, 8)
        sphere = trimesh.creation.icosphere(1)
        with pytest.raises(ValueError, match="does not exist"):
            from_mesh(str(tmp_path / "missing.obj"), cam)
        bad = tmp_path / "bad.glb"
        bad.write_bytes(b"not a mesh at all")
        with pytest.raises(ValueError, match="bad.glb"):
            from_mesh(bad, cam)
        with pytest.raises(ValueError, match="empty"):
            from_mesh(trimesh.Trimesh(), cam)
        with pytest.raises(ValueError, match="non-empty"):
            from_mesh([], cam)
        with pytest.raises(TypeError, match="PinholeCamera"):
            from_mesh(sphere, torch.eye(4))
        with pytest.raises(ValueError, match="backend"):
            from_mesh(sphere, cam, backend="optix")
        with pytest.raises(ValueError, match="normals"):
            from_mesh(sphere, cam, normals="faceted")
        with pytest.raises(ValueError, match="one entry per mesh source"):
            from_mesh(sphere, cam, materials=[tp.Material(0.1, 0.5, 0.5, 8.0)] * 2)
        with pytest.raises(ValueError, match="per-mesh material"):
            from_mesh(sphere, cam, materials=tp.Material(0.1, torch.ones(1, 3, 8, 8), 0.5, 8.0))
        with pytest.raises(TypeError, match="Material"):
            from_mesh(sphere, cam, materials="shiny")
        k = cam.intrinsics.clone()
        k[:, 0, 0] = -10.0
        with pytest.raises(ValueError, match="focal"):
            from_mesh(sphere, PinholeCamera(k, cam.extrinsics, cam.height, cam.width))
        with pytest.raises(ValueError, match="image size"):
            from_mesh(sphere, PinholeCamera(cam.intrinsics, cam.extrinsics, cam.height * 0, cam.width))


class TestUnusableGeometry:
    """Faces with NaN, Inf or huge vertices, unusable meshes and folders: the same answer from both backends."""

    @staticmethod
    def spoiled(value: float, vertices=(5,)) -> tuple[trimesh.Trimesh, trimesh.Trimesh, np.ndarray]:
        clean = trimesh.creation.icosphere(2)
        v = clean.vertices.copy()
        v[list(vertices)] = value
        dropped = np.flatnonzero(np.isin(clean.faces, vertices).any(1))
        return clean, trimesh.Trimesh(v, clean.faces, process=False), dropped

    @pytest.mark.parametrize("backend", sorted({*BACKENDS, "numpy"}))
    @pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e300, 2e18])
    def test_faces_dropped_with_a_warning(self, backend, value):
        clean, bad, dropped = self.spoiled(value)
        cam = look_at((0.0, 0.0, 4.0), height=11, width=11, fov_degrees=30, dtype=torch.float64)
        ref = from_mesh(clean, cam, backend=backend)
        with pytest.warns(RuntimeWarning, match=r"meshes\[0\]: dropped 5 of 320 faces"):
            g = from_mesh(bad, cam, backend=backend)
        # Embree used to see nothing at all: now the mesh is there, only the dropped faces are missing
        seen = ref.mask & ~torch.isin(ref.face_index, torch.from_numpy(dropped))
        assert int(seen.sum()) > 60 and bool(g.mask[seen].all())
        torch.testing.assert_close(g.position * seen, ref.position * seen, rtol=0, atol=1e-5)
        # face_index counts the faces of the mesh as given, and never names a dropped face
        hit = g.face_index[g.mask]
        assert bool(((hit >= 0) & (hit < 320)).all()) and not bool(torch.isin(hit, torch.from_numpy(dropped)).any())
        assert bool(torch.isfinite(g.position).all() and torch.isfinite(g.normal).all())
        torch.testing.assert_close(g.normal.norm(dim=1)[g.mask[:, 0]], torch.ones(int(g.mask.sum())))

    def test_clean_mesh_is_untouched(self, recwarn):
        clean, _, _ = self.spoiled(np.nan)
        cam = look_at((0.0, 0.0, 4.0), height=9, width=9, fov_degrees=30)
        g = from_mesh(clean, cam)
        assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
        assert int(g.mask.sum()) > 0

    @pytest.mark.parametrize("backend", sorted({*BACKENDS, "numpy"}))
    @pytest.mark.parametrize("value", [np.nan, np.inf, 1e300, -1e19])
    def test_no_usable_face_is_an_error(self, backend, value):
        clean, bad, _ = self.spoiled(value, vertices=range(len(trimesh.creation.icosphere(2).vertices)))
        cam = look_at((0.0, 0.0, 4.0), height=8, width=8)
        with pytest.raises(ValueError, match=r"meshes\[1\]: expected finite vertex coordinates of magnitude at most"):
            from_mesh([clean, bad], cam, backend=backend)
        with pytest.raises(ValueError, match=r"meshes\[0\]: .*NaN, Inf or larger"):
            load_meshes([bad])

    @pytest.mark.filterwarnings("ignore:invalid value encountered in cast:RuntimeWarning")  # trimesh's own load
    def test_unusable_geometry_in_a_file_is_named(self, tmp_path):
        _, bad, _ = self.spoiled(1e300, vertices=range(len(trimesh.creation.icosphere(2).vertices)))
        path = tmp_path / "huge.obj"
        bad.export(path)
        with pytest.raises(ValueError, match=r"meshes\[0\] \(huge.obj\): expected finite"):
            load_meshes(path)

    def test_folder_is_not_a_mesh(self, tmp_path):
        cam = look_at((0.0, 0.0, 4.0), height=8, width=8)
        with pytest.raises(ValueError, match="expected a mesh file, got the folder"):
            from_mesh(tmp_path, cam)
        with pytest.raises(ValueError, match=r"meshes\[1\]: expected a mesh file, got the folder"):
            load_meshes([trimesh.creation.box(), str(tmp_path)])
        with pytest.raises(ValueError, match="does not exist"):  # a missing file is still reported as such
            load_meshes(tmp_path / "missing.obj")


class TestUnusableCamera:
    @pytest.mark.parametrize("name", ["eye", "target", "up"])
    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e300])
    def test_look_at_non_finite(self, name, value):
        args = {"eye": (0.0, 0.0, 4.0), "target": (0.0, 0.0, 0.0), "up": (0.0, 1.0, 0.0)}
        args[name] = (value, 0.0, 1.0)
        with pytest.raises(ValueError, match=f"^{name}: expected finite coordinates in torch.float32"):
            look_at(**args)

    def test_look_at_non_finite_in_a_batch(self):
        with pytest.raises(ValueError, match="eye: expected finite"):
            look_at(torch.tensor([[0.0, 0.0, 4.0], [math.nan, 0.0, 4.0]]))

    @pytest.mark.parametrize("kwargs,match", [
        ({"up": (0.0, 0.0, 0.0)}, "up: expected a non-zero direction"),
        ({"up": (0.0, 0.0, 1.0)}, "up not parallel"),
        ({"up": (0.0, 0.0, -3.0)}, "up not parallel"),
        ({"up": (1e-8, 0.0, 1.0)}, "up not parallel"),  # parallel up to rounding: the right axis is noise
        ({"target": (0.0, 0.0, 4.0)}, "expected target != eye"),
    ])
    def test_look_at_degenerate(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            look_at((0.0, 0.0, 4.0), **kwargs)

    def test_look_at_overflow(self):
        with pytest.raises(ValueError, match="overflow"):
            look_at((1e30, 0.0, 4.0))  # finite in float32, but its squared length is not
        with pytest.raises(ValueError, match="overflow"):
            look_at((1e300, 0.0, 4.0), dtype=torch.float64)
        assert look_at((1e15, 0.0, 4.0), dtype=torch.float64).batch_size == 1  # large but fine

    @staticmethod
    def cameras():
        cam = look_at((0.0, 0.0, 4.0), height=8, width=8)
        k, e = cam.intrinsics, cam.extrinsics

        def with_(t: torch.Tensor, index, value) -> torch.Tensor:
            t = t.clone()
            t[index] = value
            return t

        return cam, {
            "nan extrinsics": (k, with_(e, (0, 0, 3), math.nan), "finite extrinsics"),
            "inf extrinsics": (k, with_(e, (0, 2, 3), math.inf), "finite extrinsics"),
            "nan intrinsics": (with_(k, (0, 0, 2), math.nan), e, "finite intrinsics"),
            "zero extrinsics": (k, torch.zeros(1, 4, 4), "R a rotation"),
            "singular rotation": (k, with_(e, (0, 2, slice(0, 3)), 0.0), "R a rotation"),
            "scaled rotation": (k, with_(e, (0, slice(0, 3), slice(0, 3)), 2 * e[0, :3, :3]), "R a rotation"),
            "projective row": (k, with_(e, (0, 3, 2), 0.5), "bottom row"),
        }

    @pytest.mark.parametrize("case", ["nan extrinsics", "inf extrinsics", "nan intrinsics", "zero extrinsics",
                                      "singular rotation", "scaled rotation", "projective row"])
    def test_bad_camera_is_an_error(self, case):
        cam, cases = self.cameras()
        k, e, match = cases[case]
        bad = PinholeCamera(k, e, cam.height, cam.width)
        for fn in (check_camera, lambda c: from_mesh(trimesh.creation.icosphere(1), c),
                   lambda c: from_depth(torch.ones(1, 1, 8, 8), c)):
            with pytest.raises(ValueError, match=f"camera: expected {match}" if "finite" in match else match):
                fn(bad)

    def test_rounded_rotation_passes(self):
        cam = look_at((1.0, 2.0, 4.0), height=8, width=8, dtype=torch.float64)
        rounded = PinholeCamera(cam.intrinsics, cam.extrinsics.round(decimals=6), cam.height, cam.width)
        assert check_camera(rounded) == (8, 8)
        single = look_at((1.0, 2.0, 4.0), height=8, width=8)
        for low in (torch.float16, torch.bfloat16):  # stored once in low precision, read back as float32
            assert check_camera(PinholeCamera(*(x.to(low).float() for x in (single.intrinsics, single.extrinsics)),
                                              single.height, single.width)) == (8, 8)


# ---------------------------------------------------------------------------------------------------- from_depth


def plane_depth(h, w, f, normal, offset):
    """Camera-frame plane n.X = offset: depth z = offset / (n . ray) along rays with z = 1 (closed form)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - (w - 1) / 2) / f, (v - (h - 1) / 2) / f, np.ones_like(u)], -1)
    return offset / (rays @ normal), rays


def intrinsics(h, w, f, dtype=torch.float64):
    return torch.tensor([[[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]], dtype=dtype)


class TestFromDepth:
    def test_smoke(self, device, dtype):
        g = from_depth(torch.full((1, 1, 6, 7), 2.0, dtype=dtype, device=device),
                       intrinsics(6, 7, 5.0, dtype).to(device))
        assert g.position.shape == g.normal.shape == (1, 3, 6, 7) and g.mask.shape == (1, 1, 6, 7)
        assert g.position.dtype == g.normal.dtype == dtype and bool(g.mask.all())
        assert g.position.device.type == g.normal.device.type == g.mask.device.type == device.type
        # a constant depth is the fronto-parallel plane z = 2: normals (0, 0, -1) (toward the camera) and
        # positions (u - cx, v - cy) * z / f, z
        v, u = torch.meshgrid(torch.arange(6, dtype=torch.float64), torch.arange(7, dtype=torch.float64),
                              indexing="ij")
        ref_p = torch.stack([(u - 3.0) * 2.0 / 5.0, (v - 2.5) * 2.0 / 5.0, torch.full_like(u, 2.0)])[None]
        eps = torch.finfo(dtype).eps
        torch.testing.assert_close(g.position.cpu().double(), ref_p, rtol=0, atol=4 * eps)
        ref_n = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).view(1, 3, 1, 1).expand(1, 3, 6, 7)
        torch.testing.assert_close(g.normal.cpu().double(), ref_n, rtol=0, atol=4 * eps)
        torch.testing.assert_close(g.depth.cpu().double(), torch.full((1, 1, 6, 7), 2.0, dtype=torch.float64),
                                   rtol=0, atol=0)

    @pytest.mark.parametrize("b", [1, 3])
    def test_cardinality(self, b):
        depth = 1 + torch.rand(b, 1, 5, 9, dtype=torch.float64)
        g = from_depth(depth, intrinsics(5, 9, 6.0))  # one camera for the whole batch
        assert g.shape == (b, 5, 9)
        g2 = from_depth(depth, intrinsics(5, 9, 6.0).expand(b, 3, 3))
        torch.testing.assert_close(g.position, g2.position, rtol=0, atol=0)
        torch.testing.assert_close(g.normal, g2.normal, rtol=0, atol=0)
        # batch element k is the G-buffer of depth map k alone, and its positions are the unprojected depths
        v, u = torch.meshgrid(torch.arange(5, dtype=torch.float64), torch.arange(9, dtype=torch.float64),
                              indexing="ij")
        for k in range(b):
            one = from_depth(depth[k:k + 1], intrinsics(5, 9, 6.0))
            for name in ("position", "normal", "mask", "depth"):
                assert torch.equal(getattr(g, name)[k:k + 1], getattr(one, name)), (k, name)
            z = depth[k, 0]
            ref_p = torch.stack([(u - 4.0) * z / 6.0, (v - 2.0) * z / 6.0, z])
            torch.testing.assert_close(g.position[k], ref_p, rtol=0, atol=1e-15)

    @pytest.mark.parametrize("normal", [(0.0, 0.0, -1.0), (0.3, -0.2, -0.9), (-0.5, 0.4, -0.6)])
    def test_unit_plane(self, normal):
        h, w, f = 24, 32, 30.0
        n = np.array(normal) / np.linalg.norm(normal)
        depth, rays = plane_depth(h, w, f, n, -3.0)  # n faces the camera: n.X = -3 with n_z < 0
        g = from_depth(torch.from_numpy(depth)[None, None], intrinsics(h, w, f))
        ref_p = rays * depth[..., None]
        # measured: 0 (exact)
        torch.testing.assert_close(g.position[0].permute(1, 2, 0), torch.from_numpy(ref_p), rtol=0, atol=1e-14)
        got = g.normal[0, :, 1:-1, 1:-1].permute(1, 2, 0).reshape(-1, 3).numpy()
        angle = np.degrees(np.arccos(np.clip(got @ n, -1, 1)))
        assert angle.max() < 1.0

    def test_unit_sphere(self):
        h, w = 48, 48
        cam, f = sphere_camera(h, w, fov=50)
        mask, t, d = analytic_sphere(h, w, f, radius=1.0)
        depth = np.where(mask, t, 0.0)  # t along a z = 1 camera ray is the camera-frame depth
        g = from_depth(torch.from_numpy(depth)[None, None], cam)
        m = g.mask[0, 0].numpy()
        assert (m == mask).all()
        p = g.position[0].permute(1, 2, 0).numpy()
        assert np.abs(np.linalg.norm(p[mask], axis=1) - 1).max() < 1e-9  # world frame: on the unit sphere
        inner = erode(g.mask, 2)[0, 0].numpy()
        n = g.normal[0].permute(1, 2, 0).numpy()[inner]
        ref = p[inner] / np.linalg.norm(p[inner], axis=1, keepdims=True)
        angle = np.degrees(np.arccos(np.clip((n * ref).sum(1), -1, 1)))
        assert angle.max() < 1.0

    def test_round_trip_with_mesh(self):
        cam = look_at((1.0, 1.5, 4.0), height=32, width=40, dtype=torch.float64)
        mesh = trimesh.creation.icosphere(4)
        g = from_mesh(mesh, cam, dtype=torch.float64)
        d = from_depth(g.depth, cam)
        assert torch.equal(d.mask, g.mask)
        torch.testing.assert_close(d.position, g.position, rtol=0, atol=2e-14)  # measured: 2.4e-15
        inner = erode(g.mask, 2)[0, 0]
        cos = (d.normal * g.normal).sum(1)[0][inner]
        assert float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).mean()) < 1.0

    def test_background_and_gradients(self):
        depth = torch.full((1, 1, 6, 6), 2.0, dtype=torch.float64)
        depth[..., :2] = 0.0
        depth[..., 0, 5] = float("inf")
        depth[..., 1, 5] = float("nan")
        depth.requires_grad_(True)
        g = from_depth(depth, intrinsics(6, 6, 5.0))
        assert int(g.mask.sum()) == 6 * 4 - 2
        (g.position.sum() + g.normal.sum()).backward()
        assert torch.isfinite(g.position).all() and torch.isfinite(g.normal).all()
        assert torch.isfinite(depth.grad).all() and float(depth.grad[~g.mask].abs().max()) == 0

    def test_gradcheck(self):
        h, w = 4, 5
        base, _ = plane_depth(h, w, 4.0, np.array([0.2, 0.1, -0.97]) / np.linalg.norm([0.2, 0.1, -0.97]), -2.0)
        depth = (torch.from_numpy(base) + 0.05 * torch.rand(h, w, dtype=torch.float64))[None, None]
        depth.requires_grad_(True)
        k = intrinsics(h, w, 4.0)

        def fn(d):
            g = from_depth(d, k)
            return torch.cat([g.position, g.normal], 1)

        # kornia's Sobel is a tiny convolution: on a busy 2-core machine one thread is much faster than two.
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            assert torch.autograd.gradcheck(fn, (depth,))
        finally:
            torch.set_num_threads(threads)

    def test_mask_argument(self):
        depth = torch.full((1, 1, 4, 4), 1.0)
        mask = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
        mask[..., :2, :] = True
        g = from_depth(depth, intrinsics(4, 4, 3.0, torch.float32), mask=mask)
        assert torch.equal(g.mask, mask)

    def test_exception(self):
        k = intrinsics(4, 4, 3.0, torch.float32)
        with pytest.raises(ValueError, match="depth"):
            from_depth(torch.ones(1, 4, 4), k)
        with pytest.raises(TypeError, match="depth"):
            from_depth(torch.ones(1, 1, 4, 4, dtype=torch.long), k)
        with pytest.raises(ValueError, match="H, W >= 2"):
            from_depth(torch.ones(1, 1, 1, 4), k)
        with pytest.raises(ValueError, match="focal"):
            from_depth(torch.ones(1, 1, 4, 4), -k)
        with pytest.raises(ValueError, match="camera"):
            from_depth(torch.ones(1, 1, 4, 4), torch.eye(3))
        with pytest.raises(ValueError, match="batch"):
            from_depth(torch.ones(2, 1, 4, 4), k.expand(3, 3, 3))
        with pytest.raises(TypeError, match="camera"):
            from_depth(torch.ones(1, 1, 4, 4), "K")
        with pytest.raises(ValueError, match="image size"):
            from_depth(torch.ones(1, 1, 4, 4), look_at((0.0, 0.0, 3.0), height=8, width=8))
        with pytest.raises(ValueError, match="mask"):
            from_depth(torch.ones(1, 1, 4, 4), k, mask=torch.ones(4, 4, dtype=torch.bool))

    def test_focal_check_reads_values_only_where_free(self, monkeypatch):
        # The focal-length check reads the intrinsics' values, so it asks values_readable first: where reading
        # is not free (an accelerator would synchronise, a trace has no values) the check is skipped.
        import torchphong.gbuffer.depth as depth_module

        asked = []

        def unreadable(t: torch.Tensor) -> bool:
            asked.append(t)
            return False

        monkeypatch.setattr(depth_module, "values_readable", unreadable)
        k = intrinsics(4, 4, 3.0, torch.float32)
        g = from_depth(torch.ones(1, 1, 4, 4), -k)  # read, these focal lengths would be refused
        assert len(asked) == 1 and torch.equal(asked[0], -k) and g.shape == (1, 4, 4)

    def test_focal_check_on_meta_tensors(self):
        # Meta tensors have no values to read: the check must not try (it would raise on the read).
        k = intrinsics(4, 4, 3.0, torch.float32)
        g = from_depth(torch.ones(1, 1, 4, 4, device="meta"), (-k).to("meta"))
        assert g.position.device.type == "meta" and g.shape == (1, 4, 4)


# ---------------------------------------------------------------------------------------------------- cameras


class TestCamera:
    def test_look_at_projects_target_to_centre(self):
        cam = look_at(torch.tensor([[1.0, 2.0, 3.0], [-2.0, 0.5, 1.0]]), (0.1, 0.2, 0.3), height=11, width=21)
        uv = cam.project(torch.tensor([[[0.1, 0.2, 0.3]], [[0.1, 0.2, 0.3]]]))
        torch.testing.assert_close(uv, torch.tensor([[[10.0, 5.0]], [[10.0, 5.0]]]), rtol=0, atol=1e-4)
        torch.testing.assert_close(camera_position(cam), torch.tensor([[1.0, 2.0, 3.0], [-2.0, 0.5, 1.0]]))
        # +y (up) appears toward the top of the image (smaller v)
        up = cam.project(torch.tensor([[[0.1, 1.2, 0.3]], [[0.1, 1.2, 0.3]]]))
        assert bool((up[..., 1] < 5.0).all())

    def test_focal_from_fov(self):
        cam = look_at((0.0, 0.0, 5.0), height=100, width=80, fov_degrees=90.0)
        assert abs(float(cam.fx) - 50.0) < 1e-4 and float(cam.cx) == 39.5 and float(cam.cy) == 49.5
        assert check_camera(cam) == (100, 80)

    def test_from_pose_matches_look_at(self):
        ref = look_at((0.0, 1.0, 4.0), (0.0, 1.0, 0.0), height=8, width=8, dtype=torch.float64)
        pose = torch.eye(4, dtype=torch.float64)
        pose[:3, 3] = torch.tensor([0.0, 1.0, 4.0])  # OpenGL camera looking down -z with +y up
        cam = from_pose(pose, height=8, width=8, convention="opengl")
        torch.testing.assert_close(cam.extrinsics, ref.extrinsics)
        torch.testing.assert_close(from_pose(torch.linalg.inv(ref.extrinsics), height=8, width=8).extrinsics,
                                   ref.extrinsics)

    def test_exception(self):
        with pytest.raises(ValueError, match="height, width"):
            look_at((0.0, 0.0, 1.0), height=0, width=4)
        with pytest.raises(ValueError, match="focal"):
            look_at((0.0, 0.0, 1.0), focal=-3.0)
        with pytest.raises(ValueError, match="fov"):
            look_at((0.0, 0.0, 1.0), fov_degrees=180.0)
        with pytest.raises(ValueError, match="parallel"):
            look_at((0.0, 2.0, 0.0))
        with pytest.raises(ValueError, match="eye"):
            look_at((0.0, 2.0))
        with pytest.raises(ValueError, match="convention"):
            from_pose(torch.eye(4), convention="blender")
        with pytest.raises(ValueError, match="pose"):
            from_pose(torch.eye(3))
        with pytest.raises(TypeError, match="PinholeCamera"):
            check_camera(None)


# ---------------------------------------------------------------------------------------------------- default scene


@pytest.fixture(scope="module")
def scene():
    return default_scene(40, 60)


class TestDefaultScene:
    def test_smoke(self, scene):
        g = scene.gbuffer
        assert g.shape == (1, 40, 60) and scene.camera_position.shape == (1, 3)
        assert scene.lights.num_lights == 3 and len(scene.materials) == 4
        kinds = scene.lights.position[0, :, 3].tolist()
        assert kinds.count(0.0) == 1 and bool((scene.lights.spot_cos_cutoff[0] > -1).sum() == 1)
        assert sorted(g.material_id.unique().tolist()) == [-1, 0, 1, 2, 3]
        assert isinstance(scene.camera, PinholeCamera)

    def test_materials_are_the_ground_truth(self, scene):
        g = scene.gbuffer
        for i, m in enumerate(scene.materials):
            on = g.material_id[0, 0] == i
            assert bool((g.material.diffuse[0, :, on] == torch.as_tensor(m.diffuse)[:, None]).all())
            assert bool((g.material.shininess[0, 0, on] == m.shininess).all())
        spec = [float(torch.as_tensor(m.specular).max()) for m in scene.materials]
        assert max(spec) >= 0.8 and min(spec) <= 0.05  # one shiny and one matte material at least

    @pytest.mark.parametrize("model", tp.MODELS)
    def test_render(self, scene, model):
        image = scene.render(model)
        assert image.shape == (1, 3, 40, 60) and bool(torch.isfinite(image).all())
        fg = scene.gbuffer.mask[0, 0]
        assert float(image[0, :, fg].mean()) > 0.1 and float(image[0, :, fg].std()) > 0.02  # not blank

    def test_light_moves_change_lit_pixels(self, scene):
        before = scene.render()
        lights = dataclasses_replace_position(scene.lights, 0, torch.tensor([-3.0, 2.0, 1.0, 1.0]))
        after = scene.render(lights=lights)
        fg = scene.gbuffer.mask[0, 0]
        changed = (after - before).abs().amax(1)[0][fg] > 1e-3
        assert float(changed.float().mean()) > 0.5
        assert torch.equal(after[:, :, ~fg], before[:, :, ~fg])

    def test_device_dtype(self):
        s = default_scene(8, 8, dtype=torch.float64)
        assert s.gbuffer.position.dtype == s.lights.position.dtype == s.camera_position.dtype == torch.float64
        image = s.render()
        assert image.dtype == torch.float64
        # the values: the scene's G-buffer, lights and ambient light shaded by the independent reference
        g = s.gbuffer
        background = torch.tensor([0.02, 0.022, 0.03], dtype=torch.float64)
        ref = reference_shade(g.normal, g.position, s.camera_position, s.lights, g.material,
                              ambient_light=s.ambient_light, mask=g.mask, background=background)
        assert bool(g.mask.any()) and not bool(g.mask.all())
        np.testing.assert_allclose(image.numpy(), ref, rtol=0, atol=4e-15)  # measured: 5.6e-16


def dataclasses_replace_position(lights: tp.Lights, index: int, position: torch.Tensor) -> tp.Lights:
    pos = lights.position.clone()
    pos[:, index] = position
    return tp.Lights(**{**{f: getattr(lights, f) for f in lights.__dataclass_fields__}, "position": pos})
