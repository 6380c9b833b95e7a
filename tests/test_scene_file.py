"""Scene files (``tp.scene.load`` / ``tp.scene.save``) and ``torchphong render --scene`` / ``--save-scene``."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from kornia.geometry.camera import PinholeCamera
from PIL import Image

import torchphong as tp
from torchphong.camera import look_at
from torchphong.cli import main
from torchphong.lights import Lights
from torchphong.material import Material
from torchphong.scene import SceneDescription, load, save

SIZE = ["--size", "24", "32"]
LIGHT_FIELDS = ("position", "diffuse", "specular", "ambient", "attenuation", "spot_direction", "spot_cos_cutoff",
                "spot_exponent")


def write(path: Path, data) -> Path:
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def t(*v: float) -> torch.Tensor:
    return torch.tensor(v).view(1, 1, -1)


def random_scene(seed: int, folder: Path, views: int = 1) -> SceneDescription:
    """Every light kind with every field it has, random values; materials as floats and as (3,) tensors."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape, lo=0.0, hi=1.0):
        return lo + (hi - lo) * torch.rand(*shape, generator=g)

    lights = Lights.cat([
        Lights.point(u(1, 1, 3, lo=-5, hi=5), u(1, 1, 3), u(1, 1, 3), u(1, 1, 3), u(1, 1, 3) + 0.01),
        Lights.directional(u(1, 1, 3, lo=-1, hi=1), u(1, 1, 3), u(1, 1, 3), u(1, 1, 3)),
        Lights.spot(u(1, 1, 3, lo=-5, hi=5), u(1, 1, 3, lo=-1, hi=1), float(u(1, lo=1, hi=89)), float(u(1, hi=50)),
                    u(1, 1, 3), u(1, 1, 3), u(1, 1, 3), u(1, 1, 3) + 0.01),
        Lights.point(u(1, 1, 3, lo=-5, hi=5), u(1, 1, 3), u(1, 1, 3)),  # the defaults: no ambient, (1, 0, 0)
    ])
    materials = [
        Material(u(3), u(3), u(3), float(u(1, hi=100)), u(3)),
        Material(float(u(1)), float(u(1)), float(u(1)), float(u(1, hi=100))),
    ]
    eye = u(views, 3, lo=2, hi=6)
    camera = look_at(eye, u(3, lo=-0.5, hi=0.5), height=int(u(1, lo=8, hi=64)), width=int(u(1, lo=8, hi=64)),
                     fov_degrees=float(u(1, lo=20, hi=90)), dtype=torch.float64)
    return SceneDescription(lights=lights, materials=materials, ambient_light=u(3), camera=camera,
                            meshes=[folder / "a.obj", folder / "sub" / "b.ply"], model="blinn-phong",
                            material_names=["first", ""])


def assert_lights_equal(a: Lights, b: Lights) -> None:
    ra, rb = a.resolved(), b.resolved()
    for name in LIGHT_FIELDS:
        assert torch.equal(getattr(ra, name), getattr(rb, name)), name


def as_rgb(v) -> torch.Tensor:
    return torch.as_tensor(v, dtype=torch.float32).expand(3) if not isinstance(v, torch.Tensor) or v.numel() == 1 \
        else v.float()


def assert_materials_equal(a: list[Material], b: list[Material]) -> None:
    assert len(a) == len(b)
    for ma, mb in zip(a, b):
        for f in ("ambient", "diffuse", "specular", "emission"):
            va, vb = getattr(ma, f), getattr(mb, f)
            assert (va is None) == (vb is None), f
            if va is not None:
                assert type(va) is type(vb) and torch.equal(as_rgb(va), as_rgb(vb)), f
        assert float(ma.shininess) == float(mb.shininess)


def base_file() -> dict:
    """A valid file with one light of each kind, a camera and a material: the cases below break one field."""
    return {
        "format": "torchphong-scene", "version": 1,
        "lights": [
            {"kind": "point", "position": [1, 2, 3], "diffuse": 1, "specular": [1, 0.5, 0.5]},
            {"kind": "directional", "direction": [0, 1, 0], "diffuse": 0.5, "specular": 0.5},
            {"kind": "spot", "position": [0, 4, 0], "direction": [0, -1, 0], "cutoff_degrees": 30, "exponent": 2,
             "diffuse": [0.2, 0.9, 0.2], "specular": 0.3},
        ],
        "camera": {"eye": [0, 1, 5], "target": [0, 0, 0], "fov_degrees": 45, "height": 16, "width": 24},
        "materials": [{"name": "red", "ambient": 0.1, "diffuse": [0.8, 0.1, 0.1], "specular": 0.5, "shininess": 32}],
        "ambient_light": [0.1, 0.1, 0.12],
        "model": "phong",
        "meshes": ["ball.obj"],
    }


class TestRoundTrip:
    @pytest.mark.parametrize("seed", range(5))
    def test_save_load_equal(self, tmp_path, seed):
        scene = random_scene(seed, tmp_path, views=1 + seed % 3)
        again = load(save(tmp_path / "scene.json", scene))
        assert_lights_equal(again.lights, scene.lights)
        assert again.lights.batch_size == 1 and again.lights.num_lights == 4
        assert_materials_equal(again.materials, scene.materials)
        assert torch.equal(again.ambient_light, scene.ambient_light)
        assert torch.equal(again.camera.intrinsics, scene.camera.intrinsics)
        assert torch.equal(again.camera.extrinsics, scene.camera.extrinsics)
        assert torch.equal(again.camera.height, scene.camera.height) and again.camera.batch_size == 1 + seed % 3
        assert again.meshes == [tmp_path / "a.obj", tmp_path / "sub" / "b.ply"]
        assert again.model == "blinn-phong" and again.material_names == ["first", ""]

    def test_file_is_plain_json_with_relative_meshes(self, tmp_path):
        path = save(tmp_path / "scene.json", random_scene(0, tmp_path, views=2))
        data = json.loads(path.read_text())
        assert data["format"] == "torchphong-scene" and data["version"] == 1
        assert [light["kind"] for light in data["lights"]] == ["point", "directional", "spot", "point"]
        assert data["meshes"] == ["a.obj", "sub/b.ply"] and len(data["cameras"]) == 2 and "camera" not in data
        assert set(data["cameras"][0]) == {"intrinsics", "extrinsics", "height", "width"}

    def test_short_numbers(self, tmp_path):
        """float32 values are written as a person types them, and still read back exactly."""
        lights = Lights.spot(t(0.0, 4.0, 0.1), t(0.0, -1.0, 0.0), 28.0, 6.0, t(0.3, 0.7, 0.35), t(0.8, 0.8, 0.8))
        scene = SceneDescription(lights, [], torch.tensor([0.1, 0.1, 0.12]), None, [])
        light = json.loads(save(tmp_path / "s.json", scene).read_text())["lights"][0]
        assert light["position"] == [0.0, 4.0, 0.1] and light["diffuse"] == [0.3, 0.7, 0.35]
        assert light["cutoff_degrees"] == 28.0 and light["specular"] == 0.8
        assert_lights_equal(load(tmp_path / "s.json").lights, lights)

    def test_relative_mesh_paths_resolve_against_the_file(self, tmp_path):
        (tmp_path / "scenes").mkdir()
        data = base_file()
        data["meshes"] = ["../meshes/ball.obj", str(tmp_path / "abs.ply")]
        data["materials"] = data["materials"] * 2
        scene = load(write(tmp_path / "scenes" / "s.json", data))
        assert scene.meshes == [tmp_path / "meshes" / "ball.obj", tmp_path / "abs.ply"]
        assert all(p.is_absolute() for p in scene.meshes)

    def test_batched_lights(self, tmp_path):
        one = Lights.point(t(1.0, 2.0, 3.0), t(1.0, 1.0, 1.0), t(0.5, 0.5, 0.5))
        same = one.apply(lambda x: x.expand(3, *x.shape[1:]))
        scene = SceneDescription(same, [], torch.zeros(3), None, [])
        assert_lights_equal(load(save(tmp_path / "s.json", scene)).lights, one)
        differ = Lights.point(t(1.0, 2.0, 3.0), torch.rand(3, 1, 3), t(0.5, 0.5, 0.5))
        with pytest.raises(ValueError, match=r"one light set.*lights\.diffuse.*batch of 3"):
            save(tmp_path / "d.json", SceneDescription(differ, [], torch.zeros(3), None, []))

    def test_requires_grad_is_written(self, tmp_path):
        diffuse = torch.tensor([0.25, 0.5, 0.75], requires_grad=True)
        pos = torch.tensor([[[1.0, 2.0, 3.0]]], requires_grad=True)
        lights = Lights.point(pos, torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        scene = SceneDescription(lights, [Material(0.1, diffuse, 0.5, 8.0)], torch.zeros(3), None, [])
        again = load(save(tmp_path / "s.json", scene))
        assert torch.equal(again.materials[0].diffuse, diffuse.detach())
        assert torch.equal(again.lights.position, torch.tensor([[[1.0, 2.0, 3.0, 1.0]]]))

    def test_material_maps_are_refused(self, tmp_path):
        scene = SceneDescription(Lights.point(t(1.0, 2.0, 3.0), t(1.0, 1.0, 1.0), t(1.0, 1.0, 1.0)),
                                 [Material(0.1, torch.rand(1, 3, 4, 4), 0.5, 8.0)], torch.zeros(3), None, [])
        with pytest.raises(ValueError, match=r"materials\[0\]\.diffuse.*\(1, 3, 4, 4\)"):
            save(tmp_path / "s.json", scene)

    def test_save_checks_the_folder(self, tmp_path):
        lights = Lights.point(t(1.0, 2.0, 3.0), t(1.0, 1.0, 1.0), t(1.0, 1.0, 1.0))
        scene = SceneDescription(lights, [], torch.zeros(3), None, [])
        with pytest.raises(ValueError, match="does not exist"):
            save(tmp_path / "missing" / "s.json", scene)


class TestReading:
    def test_hand_written_file_is_the_lights_built_by_hand(self, tmp_path):
        scene = load(write(tmp_path / "scene.json", base_file()))
        expected = Lights.cat([
            Lights.point(t(1.0, 2.0, 3.0), t(1.0, 1.0, 1.0), t(1.0, 0.5, 0.5)),
            Lights.directional(t(0.0, 1.0, 0.0), t(0.5, 0.5, 0.5), t(0.5, 0.5, 0.5)),
            Lights.spot(t(0.0, 4.0, 0.0), t(0.0, -1.0, 0.0), 30.0, 2.0, t(0.2, 0.9, 0.2), t(0.3, 0.3, 0.3)),
        ])
        assert_lights_equal(scene.lights, expected)
        assert abs(float(scene.lights.spot_cos_cutoff[0, 2]) - math.cos(math.radians(30))) < 1e-7
        # Shaded on random surfaces: the same picture as the hand-built lights.
        g = torch.Generator().manual_seed(0)
        normal = torch.nn.functional.normalize(torch.randn(2, 3, 8, 8, generator=g), dim=1)
        position = torch.randn(2, 3, 8, 8, generator=g)
        eye = torch.tensor([0.0, 1.0, 5.0])
        m = scene.materials[0]
        a = tp.shade(normal, position, eye, scene.lights, m, ambient_light=scene.ambient_light)
        b = tp.shade(normal, position, eye, expected, Material(0.1, torch.tensor([0.8, 0.1, 0.1]), 0.5, 32.0),
                     ambient_light=torch.tensor([0.1, 0.1, 0.12]))
        assert torch.equal(a, b) and a.abs().sum() > 0
        assert scene.material_names == ["red"] and scene.model == "phong"
        assert scene.meshes == [tmp_path / "ball.obj"]

    def test_directional_direction_points_toward_the_light(self, tmp_path):
        """A directional light of direction +y lights a surface facing +y (Lambert: n . l = 1) and leaves one
        facing -y dark."""
        data = {"format": "torchphong-scene", "version": 1,
                "lights": [{"kind": "directional", "direction": [0, 3, 0], "diffuse": 1, "specular": 0}]}
        lights = load(write(tmp_path / "s.json", data)).lights
        normal = torch.tensor([0.0, 1.0, 0.0]).view(1, 3, 1, 1) * torch.tensor([1.0, -1.0]).view(1, 1, 1, 2)
        out = tp.shade(normal, torch.zeros(1, 3, 1, 2), torch.tensor([0.0, 5.0, 5.0]), lights,
                       Material(0.0, 0.5, 0.0, 1.0))
        torch.testing.assert_close(out[0, :, 0, 0], torch.full((3,), 0.5))
        assert float(out[0, :, 0, 1].abs().max()) == 0.0

    def test_defaults(self, tmp_path):
        data = {"format": "torchphong-scene", "version": 1,
                "lights": [{"kind": "point", "position": [0, 0, 1], "diffuse": 1, "specular": 1}]}
        scene = load(write(tmp_path / "s.json", data))
        r = scene.lights.resolved()
        assert torch.equal(r.attenuation, t(1.0, 0.0, 0.0)) and torch.equal(r.ambient, t(0.0, 0.0, 0.0))
        assert scene.camera is None and scene.materials == [] and scene.meshes == [] and scene.model == "phong"
        assert torch.equal(scene.ambient_light, torch.zeros(3))

    def test_no_lights_load(self, tmp_path):
        data = {"format": "torchphong-scene", "version": 1, "lights": [], "meshes": "default"}
        scene = load(write(tmp_path / "s.json", data))
        assert scene.lights.num_lights == 0 and scene.meshes == "default"

    @pytest.mark.parametrize("form", ["fov", "focal"])
    def test_look_at_form_is_look_at(self, tmp_path, form):
        data = base_file()
        data["camera"] = {"eye": [1, 2, 5], "target": [0, 0.5, 0], "up": [0, 1, 0.1], "height": 20, "width": 30}
        data["camera"].update({"fov_degrees": 50} if form == "fov" else {"focal": 40})
        camera = load(write(tmp_path / "s.json", data)).camera
        kw = {"fov_degrees": 50.0} if form == "fov" else {"focal": 40.0}
        expected = look_at((1.0, 2.0, 5.0), (0.0, 0.5, 0.0), (0.0, 1.0, 0.1), height=20, width=30,
                           dtype=torch.float64, **kw)
        assert torch.equal(camera.intrinsics, expected.intrinsics)
        assert torch.equal(camera.extrinsics, expected.extrinsics)
        # The projection of the target is the image centre (kornia: integer pixel centres).
        torch.testing.assert_close(camera.project(torch.tensor([[[0.0, 0.5, 0.0]]], dtype=torch.float64)),
                                   torch.tensor([[[14.5, 9.5]]], dtype=torch.float64))

    def test_cameras_list_and_pinhole_form(self, tmp_path):
        data = base_file()
        del data["camera"]
        k = [[30.0, 0.0, 11.5], [0.0, 30.0, 7.5], [0.0, 0.0, 1.0]]
        e = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 5], [0, 0, 0, 1]]
        data["cameras"] = [{"eye": [0, 0, 5], "focal": 30, "height": 16, "width": 24},
                           {"intrinsics": k, "extrinsics": e, "height": 16, "width": 24}]
        camera = load(write(tmp_path / "s.json", data)).camera
        assert camera.batch_size == 2 and camera.intrinsics.dtype == torch.float64
        k4 = torch.eye(4, dtype=torch.float64)
        k4[:3, :3] = torch.tensor(k)
        assert torch.equal(camera.intrinsics[1], k4)
        assert torch.equal(camera.extrinsics[1], torch.tensor(e, dtype=torch.float64))
        # Both describe a camera at z = 5 looking at the origin with up +y: the same projection.
        x = torch.tensor([[[0.3, 0.2, 0.1]]], dtype=torch.float64)
        p = camera.project(x.expand(2, 1, 3))
        torch.testing.assert_close(p[0], p[1])


def mutate(path: str, value=None, delete: bool = False):
    """A function that sets (or deletes) the field at ``path`` (dots and [i]) of a copy of :func:`base_file`."""
    def apply(data: dict) -> dict:
        data = copy.deepcopy(data)
        keys = [int(k) if k.isdigit() else k for k in path.replace("[", ".").replace("]", "").split(".")]
        parent = data
        for k in keys[:-1]:
            parent = parent[k]
        if delete:
            del parent[keys[-1]]
        else:
            parent[keys[-1]] = value
        return data
    return apply


BAD = [
    # (what is broken, the change, the field path and words the message must hold)
    ("colour word", mutate("lights[2].diffuse", "red"),
     'lights[2].diffuse: expected a number or 3 numbers, got "red"'),
    ("two colour values", mutate("lights[0].specular", [1, 1]), "lights[0].specular: expected a number or 3"),
    ("negative colour", mutate("lights[1].diffuse", [0.5, -0.1, 0.5]),
     "lights[1].diffuse: expected colour values >= 0"),
    ("non-finite", mutate("lights[0].position", [1, float("nan"), 3]), "lights[0].position[1]: expected a finite"),
    ("infinite", mutate("ambient_light", float("inf")), "ambient_light: expected a finite number"),
    ("beyond float32", mutate("lights[0].diffuse", 1e39), "lights[0].diffuse: expected a number within the float32"),
    ("missing field", mutate("lights[0].position", delete=True), 'lights[0]: missing required key "position"'),
    ("missing kind", mutate("lights[1].kind", delete=True), 'lights[1]: missing required key "kind"'),
    ("unknown kind", mutate("lights[0].kind", "area"), 'lights[0].kind: expected one of point, directional, spot'),
    ("typo", mutate("lights[0].difuse", 1), 'lights[0]: unknown key "difuse" (allowed: kind, position, diffuse'),
    ("key of another kind", mutate("lights[1].position", [0, 1, 0]), 'lights[1]: unknown key "position"'),
    ("top-level typo", mutate("ambient", 0.1), 'unknown key "ambient" (allowed: format, version, lights'),
    ("wrong type", mutate("lights[0].position", "1,2,3"), 'lights[0].position: expected 3 numbers, got "1,2,3"'),
    ("bool", mutate("materials[0].shininess", True), "materials[0].shininess: expected a number, got true"),
    ("negative shininess", mutate("materials[0].shininess", -1), "materials[0].shininess: expected a number >= 0"),
    ("material typo", mutate("materials[0].shinyness", 3), 'materials[0]: unknown key "shinyness"'),
    ("material missing", mutate("materials[0].diffuse", delete=True), 'materials[0]: missing required key "diffuse"'),
    ("material name", mutate("materials[0].name", 3), "materials[0].name: expected a string"),
    ("zero direction", mutate("lights[1].direction", [0, 0, 0]), "lights[1].direction: expected a non-zero"),
    ("cutoff", mutate("lights[2].cutoff_degrees", 200), "lights[2].cutoff_degrees: expected a number <= 180"),
    ("exponent", mutate("lights[2].exponent", -2), "lights[2].exponent: expected a number >= 0"),
    ("attenuation", mutate("lights[0].attenuation", [0, 0, 0]), "lights[0].attenuation: expected 3 numbers (c, l, q)"),
    ("lights not a list", mutate("lights", {"kind": "point"}), "lights: expected a list of lights"),
    ("no lights key", mutate("lights", delete=True), 'missing required key "lights"'),
    ("version", mutate("version", 2), "version: expected 1"),
    ("no version", mutate("version", delete=True), "version: missing"),
    ("format", mutate("format", "gltf"), 'format: expected "torchphong-scene", got "gltf"'),
    ("model", mutate("model", "pbr"), "model: expected one of phong, blinn-phong, phong-fast"),
    ("meshes", mutate("meshes", "bunny.obj"), 'meshes: expected "default" or a list of mesh file paths'),
    ("materials per mesh", mutate("meshes", ["a.obj", "b.obj"]), "materials: expected one material per mesh (2)"),
    ("camera height", mutate("camera.height", 0), "camera.height: expected a whole number > 0, got 0"),
    ("camera float size", mutate("camera.width", 24.5), "camera.width: expected a whole number > 0"),
    ("camera typo", mutate("camera.fov", 40), 'camera: unknown key "fov" (allowed: eye, height, width, target'),
    ("camera form", mutate("camera", {"position": [0, 0, 1]}), "camera: expected a look-at camera"),
    ("fov and focal", mutate("camera.focal", 30), 'camera: expected "fov_degrees" or "focal", not both'),
    ("fov", mutate("camera.fov_degrees", 180), "camera.fov_degrees: expected degrees in (0, 180)"),
    ("eye on target", mutate("camera.eye", [0, 0, 0]), "camera: "),
    ("intrinsics", mutate("camera", {"intrinsics": [[1, 0], [0, 1]], "extrinsics": [[1, 0, 0, 0]] * 4, "height": 4,
                                     "width": 4}), "camera.intrinsics: expected a 3x3 or 4x4 matrix"),
    ("extrinsics entry", mutate("camera", {"intrinsics": [[10, 0, 2], [0, 10, 2], [0, 0, 1]],
                                           "extrinsics": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, "x"], [0, 0, 0, 1]],
                                           "height": 4, "width": 4}), "camera.extrinsics[2][3]: expected a number"),
    # A pinhole camera with a typo is checked as a pinhole camera: the typo named, not the generic message.
    ("pinhole typo", mutate("camera", {"intrinsic": [[10, 0, 2], [0, 10, 2], [0, 0, 1]],
                                       "extrinsics": [[1, 0, 0, 0]] * 4, "height": 4, "width": 4}),
     'camera: unknown key "intrinsic" (allowed: intrinsics, extrinsics, height, width)'),
    ("pinhole typos only", lambda d: {**{k: v for k, v in d.items() if k != "camera"},
                                      "cameras": [{"intrinsic": [[10, 0, 2], [0, 10, 2], [0, 0, 1]],
                                                   "extrinsic": [[1, 0, 0, 0]] * 4, "height": 4, "width": 4}]},
     'cameras[0]: unknown key "intrinsic" (allowed: intrinsics, extrinsics, height, width)'),
    ("pinhole missing", mutate("camera", {"extrinsics": [[1, 0, 0, 0]] * 4, "height": 4, "width": 4}),
     'camera: missing required key "intrinsics"'),
    ("look-at typo", mutate("camera", {"eyes": [0, 0, 5], "height": 4, "width": 4}),
     'camera: unknown key "eyes" (allowed: eye, height, width, target, up, fov_degrees, focal)'),
    ("look-at missing eye", mutate("camera", {"target": [0, 0, 0], "height": 4, "width": 4}),
     'camera: missing required key "eye"'),
    ("camera and cameras", mutate("cameras", []), 'cameras: expected "camera" (one) or "cameras" (a list), not both'),
    ("two sizes", lambda d: {**{k: v for k, v in d.items() if k != "camera"},
                             "cameras": [d["camera"], {**d["camera"], "height": 8}]},
     "cameras[1]: expected the image size of cameras[0] (16 x 24"),
    ("not an object", lambda d: [d], "expected a JSON object"),
]


class TestBadFiles:
    @pytest.mark.parametrize("change,message", [case[1:] for case in BAD], ids=[case[0] for case in BAD])
    def test_one_line_naming_the_field(self, tmp_path, change, message):
        path = write(tmp_path / "scene.json", json.dumps(change(base_file())))
        with pytest.raises(ValueError) as info:
            load(path)
        text = str(info.value)
        assert "\n" not in text and text.startswith(f"{path}: ") and message in text, text

    def test_camera_form_message_is_short(self, tmp_path):
        # Neither form: one short line that says what each form needs, the value cut (not the whole matrix).
        camera = {"position": [0, 0, 1], "rotation": [[1.0, 0.0, 0.0]] * 3, "k": [[500.0, 0.0, 320.0]] * 3}
        path = write(tmp_path / "scene.json", json.dumps({**base_file(), "camera": camera}))
        with pytest.raises(ValueError) as info:
            load(path)
        text = str(info.value)
        assert text == (f'{path}: camera: expected a look-at camera (with "eye") or a pinhole camera (with '
                        '"intrinsics" and "extrinsics"), got {"position": [0, 0, 1], "rotation": [...')
        assert len(text) - len(str(path)) < 160

    def test_the_base_file_loads(self, tmp_path):
        assert load(write(tmp_path / "scene.json", base_file())).lights.num_lights == 3

    def test_invalid_json_gives_line_and_column(self, tmp_path):
        path = write(tmp_path / "scene.json", '{\n  "format": "torchphong-scene",\n  "version": 1,\n  "lights": [,]\n}')
        with pytest.raises(ValueError, match=r"scene\.json: invalid JSON at line 4 column 14: Expecting value"):
            load(path)

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nothere.json"):
            load(tmp_path / "nothere.json")

    def test_folder(self, tmp_path):
        with pytest.raises(ValueError, match="expected a scene file, got a folder"):
            load(tmp_path)


class TestDefaultScene:
    def test_description(self):
        sc = tp.scene.default_scene(24, 32)
        d = sc.description()
        assert d.meshes == "default" and d.model == "phong" and d.camera is sc.camera
        assert_lights_equal(d.lights, tp.scene.default_lights(tp.scene.DEFAULT_TARGET))
        assert_materials_equal(d.materials, tp.scene.default_materials())

    def test_saved_and_loaded_renders_the_same(self, tmp_path):
        sc = tp.scene.default_scene(24, 32)
        description = sc.description()
        again = load(save(tmp_path / "default.json", description))
        assert again.meshes == "default"

        def render(d: SceneDescription) -> torch.Tensor:
            # In float64, as rays are cast: the file holds the float32 camera's values as doubles.
            camera = PinholeCamera(*(getattr(d.camera, n).double() for n in ("intrinsics", "extrinsics", "height",
                                                                             "width")))
            g = tp.gbuffer.from_mesh(tp.scene.default_meshes(), camera, materials=d.materials, normals="auto",
                                     dtype=torch.float32)
            eye = tp.camera.camera_position(camera).float()
            return g.shade(eye, d.lights, ambient_light=d.ambient_light, model=d.model,
                           background=torch.tensor([0.02, 0.022, 0.03]))

        image = render(again)
        assert torch.equal(image, render(description))  # nothing was lost on the way through the file
        expected = sc.render()
        # The file holds the scene's float32 camera; the scene was cast with the float64 one it was made from,
        # so a silhouette pixel may flip: every other pixel is the same.
        same = (image - expected).abs().amax(1) <= 1e-5
        assert float(same.float().mean()) >= 0.99 and float(expected.std()) > 0.05


def run_cli(*args: str) -> int:
    return main(["render", *SIZE, "--quiet", *args])


class TestCommandLine:
    def test_save_scene_then_scene_is_the_same_picture(self, tmp_path, capsys):
        a, b, s = tmp_path / "a.png", tmp_path / "b.png", tmp_path / "s.json"
        assert run_cli("--out", str(a), "--save-scene", str(s)) == 0
        data = json.loads(s.read_text())
        assert data["meshes"] == "default" and len(data["lights"]) == 3 and len(data["materials"]) == 4
        assert data["camera"]["height"] == 24 and data["camera"]["width"] == 32
        # No --size: the file's camera gives it.
        assert main(["render", "--quiet", "--scene", str(s), "--out", str(b)]) == 0
        assert a.read_bytes() == b.read_bytes()

    def test_mesh_files_and_views(self, tmp_path):
        trimesh = pytest.importorskip("trimesh")
        trimesh.creation.icosphere(2).export(tmp_path / "ball.obj")
        box = trimesh.creation.box()
        box.apply_translation((1.5, 0, 0))
        box.export(tmp_path / "box.ply")
        (tmp_path / "scenes").mkdir()
        s = tmp_path / "scenes" / "m.json"
        a, b = tmp_path / "a.png", tmp_path / "b.png"
        assert run_cli(str(tmp_path / "ball.obj"), str(tmp_path / "box.ply"), "--views", "2", "--model",
                       "blinn-phong", "--diffuse", "0.2,0.5,0.9", "--out", str(a), "--save-scene", str(s)) == 0
        data = json.loads(s.read_text())
        assert data["meshes"] == ["../ball.obj", "../box.ply"] and len(data["cameras"]) == 2
        assert data["model"] == "blinn-phong" and data["materials"][1]["diffuse"] == [0.2, 0.5, 0.9]
        assert main(["render", "--quiet", "--scene", str(s), "--out", str(b)]) == 0
        assert a.read_bytes() == b.read_bytes()
        assert png(b).shape[0] == 24 and png(b).shape[1] >= 64  # two views side by side

    def test_gbuffer_has_material_id(self, tmp_path):
        npz = tmp_path / "g.npz"
        assert run_cli("--out", str(tmp_path / "a.png"), "--views", "2", "--save-gbuffer", str(npz)) == 0
        with np.load(npz) as data:
            material_id = data["material_id"]
        assert material_id.shape == (2, 1, 24, 32) and material_id.dtype == np.int64
        expected = tp.scene.default_scene(24, 32).gbuffer.material_id.numpy()
        assert np.array_equal(material_id[:1], expected)  # view 0 of the orbit is the default camera
        assert set(np.unique(material_id)) == {-1, 0, 1, 2, 3}
        x = tp.onnx.load_inputs(npz)  # the graph's inputs, without the extra array
        assert list(x) == list(tp.onnx.INPUT_NAMES)

    def test_command_line_wins(self, tmp_path):
        s = tmp_path / "s.json"
        data = base_file()
        data["meshes"] = "default"
        data["materials"] = []
        data["model"] = "phong-fast"
        del data["camera"]
        write(s, data)
        for extra in (["--model", "blinn-phong"], ["--light", "point:2,3,4:1,0.8,0.6"], ["--ambient-light", "0.3"]):
            a, b = tmp_path / "a.png", tmp_path / "b.png"
            assert run_cli("--scene", str(s), "--out", str(a), *extra) == 0
            # The same scene with the option's field written into the file instead.
            other = copy.deepcopy(data)
            if extra[0] == "--model":
                other["model"] = "blinn-phong"
            elif extra[0] == "--light":
                other["lights"] = [{"kind": "point", "position": [2, 3, 4], "diffuse": [1, 0.8, 0.6],
                                    "specular": [1, 0.8, 0.6]}]
            else:
                other["ambient_light"] = 0.3
            assert run_cli("--scene", str(write(tmp_path / "o.json", other)), "--out", str(b)) == 0
            assert a.read_bytes() == b.read_bytes(), extra
            assert run_cli("--scene", str(s), "--out", str(b)) == 0
            assert a.read_bytes() != b.read_bytes(), extra

    def test_mesh_arguments_win_over_the_files_meshes(self, tmp_path):
        trimesh = pytest.importorskip("trimesh")
        trimesh.creation.icosphere(2).export(tmp_path / "ball.obj")
        s = write(tmp_path / "s.json", {"format": "torchphong-scene", "version": 1, "meshes": "default",
                                        "ambient_light": 0.2, "lights": [{"kind": "point", "position": [2, 3, 4],
                                                                          "diffuse": [1, 0.8, 0.6],
                                                                          "specular": [1, 0.8, 0.6]}]})
        a, b = tmp_path / "a.png", tmp_path / "b.png"
        assert run_cli(str(tmp_path / "ball.obj"), "--scene", str(s), "--out", str(a)) == 0
        # The ball, framed as without --scene, under the file's light and ambient light.
        assert run_cli(str(tmp_path / "ball.obj"), "--out", str(b), "--ambient-light", "0.2", "--light",
                       "point:2,3,4:1,0.8,0.6") == 0
        assert a.read_bytes() == b.read_bytes()
        assert run_cli("--scene", str(s), "--out", str(b)) == 0  # the file's meshes: the default scene
        assert a.read_bytes() != b.read_bytes()

    def test_size_rescales_the_files_camera(self):
        import torchphong.cli.render as render

        small = look_at((0.0, 2.0, 7.0), (0.0, 0.5, 0.0), height=24, width=32, fov_degrees=40.0, dtype=torch.float64)
        big = look_at((0.0, 2.0, 7.0), (0.0, 0.5, 0.0), height=48, width=64, fov_degrees=40.0, dtype=torch.float64)
        resized = render._resized(small, 48, 64)
        torch.testing.assert_close(resized.intrinsics, big.intrinsics)
        assert torch.equal(resized.extrinsics, big.extrinsics) and tp.camera.camera_size(resized) == (48, 64)

    @pytest.mark.parametrize("content,words", [
        ('{"format": "torchphong-scene", "version": 1, "lights": [{"kind": "lamp"}]}', "lights[0].kind: expected"),
        ("{not json", "invalid JSON at line 1 column 2"),
        (None, "scene file does not exist"),
        ('{"format": "torchphong-scene", "version": 1, "lights": [], "meshes": []}', 'has no meshes ("meshes": [])'),
    ])
    def test_bad_scene_file_exits_2_with_one_line(self, tmp_path, capsys, content, words):
        s = tmp_path / "s.json"
        if content is not None:
            s.write_text(content)
        assert run_cli("--scene", str(s), "--out", str(tmp_path / "a.png")) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "Traceback" not in err[0], err
        assert err[0].startswith("torchphong render: error: --scene: ") and words in err[0] and str(s) in err[0]
        assert not (tmp_path / "a.png").exists()

    def test_save_scene_is_checked_before_the_work(self, tmp_path, capsys, monkeypatch):
        import torchphong.cli.render as render

        monkeypatch.setattr(render, "default_meshes", lambda: pytest.fail("meshes loaded before --save-scene"))
        assert run_cli("--out", str(tmp_path / "a.png"), "--save-scene", str(tmp_path / "no" / "s.json")) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--save-scene: folder" in err[0] and "does not exist" in err[0]

    def test_help_states_the_precedence(self, capsys):
        with pytest.raises(SystemExit):
            main(["render", "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "--scene FILE" in text and "--save-scene FILE" in text
        assert "an option given on the command line wins over the file" in text


def test_the_documented_example_loads(tmp_path):
    """The complete example of docs/scene-file.md is a valid file, and means what the page says."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "scene-file.md").read_text()
    block = text.split("## A complete example", 1)[1].split("```json\n", 1)[1].split("```", 1)[0]
    scene = load(write(tmp_path / "scene.json", block))
    assert scene.lights.num_lights == 3 and scene.meshes == "default" and len(scene.materials) == 4
    assert scene.material_names == ["red", "gold", "blue", "ground"]
    expected = look_at(tp.scene.DEFAULT_EYE, tp.scene.DEFAULT_TARGET, height=256, width=384,
                       fov_degrees=tp.scene.DEFAULT_FOV, dtype=torch.float64)
    assert torch.equal(scene.camera.extrinsics, expected.extrinsics)
    assert torch.equal(scene.lights.attenuation[0, 0], torch.tensor([1.0, 0.0, 0.01]))


def test_empty_gltf_loads_as_an_empty_scene(tmp_path):
    pytest.importorskip("pygltflib", reason="the [gltf] extra reads glTF scene files")
    scene = load(write(tmp_path / "scene.gltf", '{"asset": {"version": "2.0"}}'))
    assert scene.lights.num_lights == 0 and scene.camera is None and scene.meshes == [] and scene.materials == []


def test_render_refuses_to_save_a_gltf_scene_before_any_work(tmp_path, capsys):
    out = tmp_path / "r.png"
    assert main(["render", "--size", "8", "8", "--out", str(out), "--save-scene", str(tmp_path / "s.glb")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--save-scene" in err and "not glTF" in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_save_checks_types(tmp_path):
    lights = Lights.point(t(1.0, 2.0, 3.0), t(1.0, 1.0, 1.0), t(1.0, 1.0, 1.0))
    with pytest.raises(TypeError, match="scene.materials: expected a list of torchphong Material"):
        save(tmp_path / "s.json", SceneDescription(lights, [{"diffuse": 1}], torch.zeros(3), None, []))
    with pytest.raises(TypeError, match="scene.camera: expected a kornia PinholeCamera"):
        save(tmp_path / "s.json", SceneDescription(lights, [], torch.zeros(3), "front", []))
    with pytest.raises(ValueError, match="scene.model: expected one of"):
        save(tmp_path / "s.json", SceneDescription(lights, [], torch.zeros(3), None, [], model="pbr"))
