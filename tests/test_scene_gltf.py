"""glTF scene files (``torchphong.scene.gltf``): KHR_lights_punctual lights and the camera placed by nested node
transforms, checked against world positions worked out by hand here; the render command on a .glb; bad files
named by their field in one line."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from torchphong.cli import main
from torchphong.scene import load, save
from torchphong.scene.gltf import DEFAULT_HEIGHT, load_gltf

pygltflib = pytest.importorskip("pygltflib", reason="pygltflib (the [gltf] extra) is not installed")

S45 = math.sqrt(0.5)  # sin 45 degrees = cos 45 degrees
EXT = "KHR_lights_punctual"


def light_ext(i: int) -> dict:
    return {EXT: {"light": i}}


def quat(axis: str, degrees: float) -> list[float]:
    """A rotation of ``degrees`` about one coordinate axis as glTF's quaternion ``[x, y, z, w]``."""
    h = math.radians(degrees) / 2
    q = [0.0, 0.0, 0.0, math.cos(h)]
    q["xyz".index(axis)] = math.sin(h)
    return q


def lit_gltf() -> pygltflib.GLTF2:
    """Three lights and a camera under nested nodes.

    node 0 root: translation (1, 2, 3), 90 degrees about +Y, scale 2; children 1, 2, 4, 5
      node 1: translation (0, 0, 1), the point light (light 0)
      node 2: translation (0, 1, 0), -90 degrees about +X; child 3
        node 3: the spot light (light 1), no transform of its own
      node 4: -45 degrees about +X, the directional light (light 2)
      node 5: matrix (column-major) translating by (5, 0, 0), a second point light (light 0 again)
    node 6 rig: translation (0, 1, 0), scale 2; child 7
      node 7: translation (0, 0, 6), 30 degrees about +Y, the camera
    """
    column_major = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 0, 0, 1]
    nodes = [
        pygltflib.Node(translation=[1, 2, 3], rotation=quat("y", 90), scale=[2, 2, 2], children=[1, 2, 4, 5]),
        pygltflib.Node(translation=[0, 0, 1], extensions=light_ext(0)),
        pygltflib.Node(translation=[0, 1, 0], rotation=quat("x", -90), children=[3]),
        pygltflib.Node(extensions=light_ext(1)),
        pygltflib.Node(rotation=quat("x", -45), extensions=light_ext(2)),
        pygltflib.Node(matrix=column_major, extensions=light_ext(0)),
        pygltflib.Node(translation=[0, 1, 0], scale=[2, 2, 2], children=[7]),
        pygltflib.Node(translation=[0, 0, 6], rotation=quat("y", 30), camera=0),
    ]
    lights = [
        {"type": "point", "color": [1.0, 0.5, 0.25], "intensity": 4.0, "range": 10.0},
        {"type": "spot", "intensity": 10.0, "spot": {"innerConeAngle": 0.2, "outerConeAngle": 0.5}},
        {"type": "directional", "color": [0.5, 0.5, 1.0], "intensity": 2.0},
    ]
    camera = pygltflib.Camera(type="perspective", perspective=pygltflib.Perspective(yfov=0.8, aspectRatio=1.5,
                                                                                    znear=0.1))
    return pygltflib.GLTF2(scene=0, scenes=[pygltflib.Scene(nodes=[0, 6])], nodes=nodes, cameras=[camera],
                           extensions={EXT: {"lights": lights}}, extensionsUsed=[EXT])


def write(gltf: pygltflib.GLTF2, path: Path) -> Path:
    gltf.save(str(path))
    return path


# ------------------------------------------------------------------------------------------------- lights


@pytest.mark.parametrize("name", ["scene.gltf", "scene.glb"])
def test_lights_placed_by_nested_nodes(tmp_path, name):
    s = load(write(lit_gltf(), tmp_path / name))
    assert s.lights.num_lights == 4 and s.materials == [] and s.model == "phong" and s.meshes == []
    assert torch.equal(s.ambient_light, torch.zeros(3))
    pos, tol = s.lights.position[0], {"atol": 1e-5, "rtol": 0}
    # Root: p -> (1, 2, 3) + Ry(90) (2 p), with Ry(90) taking x to -z and z to x.
    # Node 1 at (0, 0, 1): 2 * (0, 0, 1) = (0, 0, 2) -> (2, 0, 0) -> (3, 2, 3).
    torch.testing.assert_close(pos[0], torch.tensor([3.0, 2.0, 3.0, 1.0]), **tol)
    # Node 3 at node 2's origin (0, 1, 0): (0, 2, 0) -> (0, 2, 0) -> (1, 4, 3). Its -Z: Rx(-90) takes (0, 0, -1)
    # to (0, -1, 0) (y' = cos y - sin z with sin = -1), which Ry keeps: the spot shines straight down.
    torch.testing.assert_close(pos[1], torch.tensor([1.0, 4.0, 3.0, 1.0]), **tol)
    torch.testing.assert_close(s.lights.spot_direction[0, 1], torch.tensor([0.0, -1.0, 0.0]), **tol)
    # Node 4: -Z under Rx(-45) is (0, -S45, -S45); Ry(90) takes (x, y, z) to (z, y, -x): (-S45, -S45, 0), the way
    # it shines; torchphong's directional direction points back toward the light, w = 0.
    torch.testing.assert_close(pos[2], torch.tensor([S45, S45, 0.0, 0.0]), **tol)
    # Node 5: translation (5, 0, 0) in the matrix's last column: (10, 0, 0) -> (0, 0, -10) -> (1, 2, -7).
    torch.testing.assert_close(pos[3], torch.tensor([1.0, 2.0, -7.0, 1.0]), **tol)


def test_intensities_attenuation_and_cone(tmp_path):
    s = load(write(lit_gltf(), tmp_path / "scene.glb"))
    full = s.lights.resolved()
    expected = torch.tensor([[4.0, 2.0, 1.0], [10.0, 10.0, 10.0], [1.0, 1.0, 2.0], [4.0, 2.0, 1.0]])
    torch.testing.assert_close(full.diffuse[0], expected)
    torch.testing.assert_close(full.specular[0], expected)
    assert torch.equal(full.ambient, torch.zeros(1, 4, 3))
    # Point and spot: the inverse-square law (range ignored); the directional light has none (w = 0).
    for m in (0, 1, 3):
        assert full.attenuation[0, m].tolist() == [0.0, 0.0, 1.0]
    torch.testing.assert_close(full.spot_cos_cutoff[0, 1], torch.tensor(math.cos(0.5)))
    assert float(full.spot_exponent[0, 1]) == 0.0  # a hard edge at the outer cone
    assert full.spot_direction[0, 0].abs().sum() == 0  # the point lights are no spots


def test_defaults_of_a_light(tmp_path):
    gltf = pygltflib.GLTF2(scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(extensions=light_ext(0))],
                           extensions={EXT: {"lights": [{"type": "spot", "spot": {}}]}})
    s = load(write(gltf, tmp_path / "spot.gltf"))
    assert s.lights.diffuse.tolist() == [[[1.0, 1.0, 1.0]]]  # white, intensity 1
    torch.testing.assert_close(s.lights.spot_cos_cutoff[0, 0], torch.tensor(math.cos(math.pi / 4)))
    torch.testing.assert_close(s.lights.spot_direction[0, 0], torch.tensor([0.0, 0.0, -1.0]))  # local -Z


def test_no_lights_and_no_scene_list(tmp_path):
    # No "scene" nor "scenes": every node that is no child is a root (node 1, a child, is reached once).
    gltf = pygltflib.GLTF2(nodes=[pygltflib.Node(children=[1]), pygltflib.Node(translation=[0, 0, 1])])
    s = load(write(gltf, tmp_path / "empty.gltf"))
    assert s.lights.num_lights == 0 and s.camera is None and s.meshes == []


# ------------------------------------------------------------------------------------------------- camera


def test_camera_projects_its_axis_to_the_centre(tmp_path):
    s = load(write(lit_gltf(), tmp_path / "scene.glb"))
    cam = s.camera
    assert cam.batch_size == 1 and cam.intrinsics.dtype == torch.float64
    h, w = DEFAULT_HEIGHT, round(DEFAULT_HEIGHT * 1.5)
    assert (int(cam.height[0]), int(cam.width[0])) == (h, w)
    # Rig: (0, 1, 0) + 2 p; the camera node at (0, 0, 6): world centre (0, 1, 12). Its axes under Ry(30):
    # -Z (forward) = (-sin 30, 0, -cos 30), +Y (up) = (0, 1, 0), +X (right) = (cos 30, 0, -sin 30).
    centre = np.array([0.0, 1.0, 12.0])
    forward = np.array([-0.5, 0.0, -math.sqrt(3) / 2])
    up, right = np.array([0.0, 1.0, 0.0]), np.array([math.sqrt(3) / 2, 0.0, -0.5])
    d = 4.0
    points = np.stack([centre + d * forward,
                       centre + d * forward + 0.5 * up,
                       centre + d * forward + 0.5 * right,
                       centre + d * forward + d * math.tan(0.4) * up])  # the top edge: yfov / 2 above the axis
    uv = cam.project(torch.tensor(points)[None])[0]
    cx, cy = (w - 1) / 2, (h - 1) / 2
    torch.testing.assert_close(uv[0], torch.tensor([cx, cy], dtype=torch.float64))
    assert abs(float(uv[1, 0]) - cx) < 1e-9 and float(uv[1, 1]) < cy  # glTF +Y: above the centre (smaller row)
    assert abs(float(uv[2, 1]) - cy) < 1e-9 and float(uv[2, 0]) > cx  # glTF +X: right of the centre
    torch.testing.assert_close(uv[3, 1], torch.tensor(cy - h / 2, dtype=torch.float64))  # the focal from yfov
    # In front of the camera: positive depth in kornia's camera frame.
    cam_frame = cam.extrinsics[0] @ torch.tensor([*points[0], 1.0], dtype=torch.float64)
    assert float(cam_frame[2]) == pytest.approx(d)


def test_camera_without_aspect_ratio_is_square(tmp_path):
    gltf = lit_gltf()
    gltf.cameras[0].perspective.aspectRatio = None
    cam = load(write(gltf, tmp_path / "scene.gltf")).camera
    assert (int(cam.height[0]), int(cam.width[0])) == (DEFAULT_HEIGHT, DEFAULT_HEIGHT)


# ------------------------------------------------------------------------------------------------- render


def box_glb(tmp_path: Path) -> Path:
    """A red unit box at the origin (trimesh), with a point light and a camera added (pygltflib)."""
    box = trimesh.creation.box()
    box.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
        baseColorFactor=[230, 40, 40, 255]))
    raw = tmp_path / "box.glb"
    trimesh.Scene(box).export(raw)
    gltf = pygltflib.GLTF2().load(str(raw))
    first = len(gltf.nodes)
    gltf.nodes += [pygltflib.Node(translation=[2, 3, 4], extensions=light_ext(0)),
                   pygltflib.Node(translation=[0.5, 0.8, 4], camera=0)]
    gltf.scenes[gltf.scene or 0].nodes += [first, first + 1]
    gltf.cameras = [pygltflib.Camera(type="perspective", perspective=pygltflib.Perspective(yfov=0.7, znear=0.1))]
    gltf.extensions = {EXT: {"lights": [{"type": "point", "intensity": 30.0}]}}
    gltf.extensionsUsed = [*(gltf.extensionsUsed or []), EXT]
    return write(gltf, tmp_path / "scene.glb")


def test_render_a_glb_scene(tmp_path, capsys):
    path = box_glb(tmp_path)
    s = load(path)
    assert s.meshes == [path.resolve()] and s.lights.num_lights == 1 and s.camera is not None
    out = tmp_path / "x.png"
    assert main(["render", "--scene", str(path), "--size", "24", "32", "--out", str(out), "--quiet"]) == 0
    with Image.open(out) as im:
        image = np.asarray(im.convert("RGB")).astype(int)
    assert image.shape == (24, 32, 3) and image.std() > 10  # not flat: the lit box on the background
    box = image[(image != image[0, 0]).any(axis=2)]  # the corner is background
    assert len(box) > 50 and (box[:, 0] > 2 * box[:, 1]).all()  # the box's red base colour, as trimesh reads it


def test_render_a_bad_glb_exits_2_in_one_line(tmp_path, capsys):
    gltf = lit_gltf()
    gltf.extensions[EXT]["lights"][1]["spot"]["outerConeAngle"] = 2.0
    path = write(gltf, tmp_path / "bad.glb")
    assert main(["render", "--scene", str(path), "--size", "24", "32", "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("torchphong render: error: --scene: ")
    assert "bad.glb: extensions.KHR_lights_punctual.lights[1].spot.outerConeAngle" in err[0]
    assert not (tmp_path / "x.png").exists()


# ------------------------------------------------------------------------------------------------- errors


def spot_of(g):
    return g.extensions[EXT]["lights"][1]["spot"]


def lights_of(g):
    return g.extensions[EXT]["lights"]


BAD = [
    (lambda g: lights_of(g)[1].update(type="area"),
     'extensions.KHR_lights_punctual.lights[1].type: expected one of point, spot, directional, got "area"'),
    (lambda g: spot_of(g).update(outerConeAngle=2.0),
     "extensions.KHR_lights_punctual.lights[1].spot.outerConeAngle: expected a number <= 1.5708, got 2.0"),
    (lambda g: spot_of(g).update(innerConeAngle=0.6),
     "extensions.KHR_lights_punctual.lights[1].spot.innerConeAngle: expected an angle < outerConeAngle"),
    (lambda g: lights_of(g)[1].pop("spot"), "extensions.KHR_lights_punctual.lights[1].spot: expected an object"),
    (lambda g: lights_of(g)[0].update(intensity=-1.0),
     "extensions.KHR_lights_punctual.lights[0].intensity: expected a number >= 0"),
    (lambda g: lights_of(g)[2].update(color="red"),
     'extensions.KHR_lights_punctual.lights[2].color: expected 3 numbers, got "red"'),
    (lambda g: lights_of(g)[0].update(range=0),
     "extensions.KHR_lights_punctual.lights[0].range: expected a number > 0"),
    (lambda g: g.nodes[3].extensions[EXT].update(light=7),
     "nodes[3].extensions.KHR_lights_punctual.light: expected the index of one of the 3 lights"),
    (lambda g: g.nodes[3].extensions.update({EXT: 1}), "nodes[3].extensions.KHR_lights_punctual: expected an object"),
    (lambda g: g.extensions.update({EXT: {"lights": {}}}), "extensions.KHR_lights_punctual.lights: expected a list"),
    (lambda g: g.nodes[2].children.append(9), "nodes[2].children[1]: expected the index of one of the 8 nodes"),
    (lambda g: g.nodes[3].__setattr__("children", [2]), "node 2 is reached twice"),
    (lambda g: g.nodes[4].__setattr__("scale", [1.0, 1.0, 0.0]), "nodes[4]: the node's world transform squeezes"),
    (lambda g: g.nodes[6].__setattr__("scale", [2.0, 2.0, -2.0]), "nodes[7]: the node's world transform mirrors"),
    (lambda g: g.nodes[2].__setattr__("rotation", [0.0, 0.0, 0.0, 0.0]), "nodes[2].rotation: expected a unit"),
    (lambda g: g.cameras[0].__setattr__("type", "orthographic"),
     "cameras[0].type: orthographic cameras are not read"),
    (lambda g: g.cameras[0].perspective.__setattr__("yfov", 0.0), "cameras[0].perspective.yfov: expected a number > 0"),
    (lambda g: g.nodes[7].__setattr__("camera", 3), "nodes[7].camera: expected the index of one of the 1 cameras"),
    (lambda g: g.__setattr__("scene", 2), "scene: expected the index of one of the 1 scenes"),
]


@pytest.mark.parametrize("mutate,message", BAD, ids=[m for _, m in BAD])
def test_bad_field_is_named_in_one_line(tmp_path, mutate, message):
    gltf = lit_gltf()
    mutate(gltf)
    path = write(gltf, tmp_path / "bad.gltf")
    with pytest.raises(ValueError) as info:
        load(path)
    text = str(info.value)
    assert "\n" not in text and text.startswith(f"{path}: ") and message in text, text


@pytest.mark.parametrize("name,content", [("junk.glb", b"\x00garbage"), ("junk.gltf", b"{not json"),
                                          ("list.gltf", b"[1, 2]")])
def test_unreadable_file(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError) as info:
        load_gltf(path)
    assert str(info.value).startswith(f"{path}: pygltflib cannot read it as glTF") and "\n" not in str(info.value)


def test_glTF_1_is_refused(tmp_path):
    path = tmp_path / "old.gltf"
    path.write_text('{"asset": {"version": "1.0"}}')  # by hand: pygltflib writes every file as version 2.0
    with pytest.raises(ValueError, match=r'old\.gltf: asset\.version: expected a glTF 2\.x version such as "2\.0", '
                                         r'got "1\.0"'):
        load(path)


def test_missing_file_folder_and_pygltflib(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="nope.glb: scene file does not exist"):
        load(tmp_path / "nope.glb")
    (tmp_path / "dir.gltf").mkdir()
    with pytest.raises(ValueError, match="dir.gltf: expected a scene file, got a folder"):
        load(tmp_path / "dir.gltf")
    path = write(lit_gltf(), tmp_path / "scene.gltf")
    monkeypatch.setitem(sys.modules, "pygltflib", None)  # import pygltflib now raises ImportError
    with pytest.raises(OSError, match=r"needs pygltflib, the \[gltf\] extra: pip install 'torchphong\[gltf\]'"):
        load(path)


def test_render_without_pygltflib_exits_2_in_one_line(tmp_path, capsys, monkeypatch):
    path = write(lit_gltf(), tmp_path / "scene.glb")
    monkeypatch.setitem(sys.modules, "pygltflib", None)
    assert main(["render", "--scene", str(path), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs pygltflib, the [gltf] extra" in err[0] and err[0].startswith("torchphong render")


def test_save_writes_json_only(tmp_path):
    s = load(write(lit_gltf(), tmp_path / "scene.glb"))
    for name in ("out.glb", "out.GLTF"):
        with pytest.raises(ValueError, match="written as torchphong-scene JSON only, not glTF"):
            save(tmp_path / name, s)
        assert not (tmp_path / name).exists()
    again = load(save(tmp_path / "out.json", s))  # the glTF's scene, as a JSON scene file
    assert torch.equal(again.lights.position, s.lights.position)
    assert torch.equal(again.camera.extrinsics, s.camera.extrinsics)
