"""Checkpoints of tp.fit: every checkpoint path is checked before any work, in both fits; a bad checkpoint or
one of another problem gives one ValueError naming the file; a bit flipped inside a stored tensor is refused on
resume too (the zip records' CRC-32 is checked; ``torch.load`` itself does not check it)."""

from __future__ import annotations

import dataclasses
import io
import math
import os
import types
import zipfile

import pytest
import torch
from fitting_cases import AMBIENT, CAMERA, fit, fit_with, sphere_scene, stereo_scene

import torchphong as tp

KW = {"init": "constant", "optimizer": "adam", "steps": 3}


@pytest.fixture
def saved(tmp_path):
    """The checkpoint of a short Adam fit of a small sphere, which the resume tests start from (and damage):
    ``(gbuffer, lights, image, path)``."""
    g, lights, _, image = sphere_scene(12)
    path = tmp_path / "ck.pt"
    fit(image, g, lights, checkpoint=path, **KW)
    return g, lights, image, path


def _payload_offsets(data: bytes) -> dict[str, tuple[int, int]]:
    """``name -> (first byte, size)`` of each tensor record's stored bytes (``archive/data/<key>``)."""
    out = {}
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        for info in archive.infolist():
            if "/data/" in info.filename and info.file_size:
                header = data[info.header_offset:info.header_offset + 30]
                start = info.header_offset + 30 + int.from_bytes(header[26:28], "little") + \
                    int.from_bytes(header[28:30], "little")  # past the local header, its name and its extra field
                out[info.filename] = start, info.file_size
    return out


class TestCheckpointIntegrity:
    def test_flipped_bit_in_a_tensor(self, saved, tmp_path):
        g, lights, image, good = saved
        data = bytearray(good.read_bytes())
        records = _payload_offsets(bytes(data))
        name, (start, size) = max(records.items(), key=lambda item: item[1][1])
        data[start + size // 2] ^= 0x10  # one bit of one stored value: the zip's structure is untouched
        path = tmp_path / "flipped.pt"
        path.write_bytes(bytes(data))
        # Without the check the damage loads silently, as another value.
        before, after = (torch.load(p, weights_only=True) for p in (good, path))
        assert any(not torch.equal(a, b) for a, b in zip(_tensors(before), _tensors(after), strict=True))
        with pytest.raises(ValueError, match="fails its CRC-32 check") as info:
            fit(image, g, lights, resume=path, **(KW | {"steps": 5}))
        message = str(info.value)
        assert str(path) in message and repr(name) in message and "\n" not in message

    def test_written_with_checksums_whatever_torch_is_set_to(self, tmp_path):
        # A fit's checkpoints carry their CRC-32 even where torch.save was told not to write them.
        g, lights, _, image = sphere_scene(12)
        path = tmp_path / "ck.pt"
        saved = torch.serialization.get_crc32_options()
        torch.serialization.set_crc32_options(False)
        try:
            fit(image, g, lights, checkpoint=path, **KW)
            assert not torch.serialization.get_crc32_options()  # the caller's setting is restored
        finally:
            torch.serialization.set_crc32_options(saved)
        with zipfile.ZipFile(path) as archive:
            assert all(info.CRC for info in archive.infolist()) and archive.testzip() is None
        assert fit(image, g, lights, resume=path, **(KW | {"steps": 5})).resumed_from == 3


def _tensors(value):
    """Every tensor in a nested dict / list, in a fixed order."""
    if isinstance(value, torch.Tensor):
        return [value]
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list | tuple) else ()
    return [t for item in items for t in _tensors(item)]


class _Payload:
    """A pickled object whose loading would run code: ``weights_only=True`` must refuse it unrun."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _no_work(monkeypatch):
    """Any work of either fit after its options are checked fails the test."""
    monkeypatch.setattr(tp.fit.material_fit, "_fitted_pixels", lambda *a, **k: pytest.fail("work done"))
    monkeypatch.setattr(tp.fit.normal_recovery, "_observations", lambda *a, **k: pytest.fail("work done"))


class TestCheckpointFiles:
    """Every checkpoint path is checked before any work, in both fits."""

    @pytest.mark.parametrize("where,message", [
        ("missing/ck.pt", "checkpoint: folder .* does not exist"),
        (".", "checkpoint: expected a file to write, got the folder"),
        ("file/ck.pt", "checkpoint: expected .* to be a folder, got a file"),
        ("ck.pt.tmp/", None),  # the temporary file the checkpoint is replaced from is a folder
    ])
    def test_unwritable_path_is_refused_before_work(self, tmp_path, monkeypatch, where, message):
        (tmp_path / "file").write_text("x")
        if message is None:
            (tmp_path / "ck.pt.tmp").mkdir()
            where, message = "ck.pt", r"checkpoint: expected a file to write, got the folder .*ck\.pt\.tmp"
        path = tmp_path / where
        g, lights, _, image = sphere_scene(8)
        _, nlights, view, images = stereo_scene(8, k=3)
        _no_work(monkeypatch)
        with pytest.raises(ValueError, match=message):
            fit(image, g, lights, steps=300, checkpoint=path, checkpoint_every=1000)
        with pytest.raises(ValueError, match=message):
            fit_with(image, g, lights, tp.fit.FitOptions(checkpoint=str(path)))
        with pytest.raises(ValueError, match=message):
            tp.fit.recover_normals(images, nlights, view, checkpoint=path, progress=False)

    def test_read_only_folder_is_refused(self, tmp_path, monkeypatch):
        # Root writes anywhere, so the folder is made read-only for the check itself: os.access is what it asks.
        import torchphong._paths as paths

        folder = tmp_path / "ro"
        folder.mkdir()
        real_access = os.access
        monkeypatch.setattr(paths.os, "access",
                            lambda p, mode: False if str(p) == str(folder) else real_access(p, mode))
        g, lights, _, image = sphere_scene(8)
        _no_work(monkeypatch)
        with pytest.raises(ValueError, match="checkpoint: folder .* is not writable"):
            fit(image, g, lights, checkpoint=folder / "ck.pt")
        # The same path in a writable folder passes the check (and the stub then stops the work).
        with pytest.raises(pytest.fail.Exception, match="work done"):
            fit(image, g, lights, checkpoint=tmp_path / "ck.pt")

    def test_resume_and_type(self, tmp_path, monkeypatch):
        g, lights, _, image = sphere_scene(8)
        _no_work(monkeypatch)
        with pytest.raises(ValueError, match="resume: checkpoint file .* does not exist \\(it is a folder\\)"):
            fit(image, g, lights, resume=tmp_path)
        with pytest.raises(TypeError, match="checkpoint: expected a file path"):
            fit(image, g, lights, checkpoint=3)


class TestResume:
    """A bad checkpoint, or one of another problem, gives one ValueError naming the file."""

    def _refused(self, saved, message, path=None, **kw):
        g, lights, image, good = saved
        path = good if path is None else path
        with pytest.raises(ValueError, match=message) as info:
            fit(image, g, lights, resume=path, **(KW | {"steps": 5} | kw))
        assert str(path) in str(info.value) and "\n" not in str(info.value)

    def _edited(self, saved, edit):
        state = torch.load(saved[3], weights_only=True)
        edit(state)
        path = saved[3].with_name("edited.pt")
        torch.save(state, path)
        return path

    def test_good_checkpoint_resumes(self, saved):
        g, lights, image, path = saved
        r = fit(image, g, lights, resume=path, **(KW | {"steps": 5}))
        assert r.resumed_from == 3 and r.iterations == 5

    def test_unreadable_files(self, saved, tmp_path):
        data = saved[3].read_bytes()
        cases = {"empty.pt": (b"", "is empty"), "truncated.pt": (data[: len(data) // 2], "corrupt or truncated"),
                 "corrupt.pt": (bytes(range(256)) * 4, "corrupt or truncated"),
                 "text.pt": (b"not a checkpoint\n", "corrupt or truncated")}
        for name, (content, message) in cases.items():
            (tmp_path / name).write_bytes(content)
            self._refused(saved, message, tmp_path / name)

    def test_pickle_payload_never_runs(self, saved, tmp_path):
        marker = tmp_path / "payload-ran"
        path = tmp_path / "payload.pt"
        torch.save({"format": "torchphong.fit/2", "theta": _Payload(marker)}, path)
        self._refused(saved, "other than plain tensors, which are never loaded", path)
        assert not marker.exists()

    def test_not_a_checkpoint(self, saved, tmp_path):
        torch.save([1, 2, 3], tmp_path / "list.pt")
        self._refused(saved, "is not a torchphong fit checkpoint", tmp_path / "list.pt")
        path = self._edited(saved, lambda s: s.update(format="torchphong.fit/1"))
        self._refused(saved, "older torchphong", path)

    @pytest.mark.parametrize("edit,message", [
        (lambda s: s.pop("theta"), "lacks 'theta'"),
        (lambda s: s.pop("optimizer"), "lacks 'optimizer'"),
        (lambda s: s.update(iteration="3"), "'iteration' is a str, expected int"),
        (lambda s: s["theta"].pop("diffuse"), "'theta' holds"),
        (lambda s: s["theta"].update(diffuse=torch.zeros(2, 3)),
         r"theta\['diffuse'\] has shape \(2, 3\), expected \(1, 3\)"),
        (lambda s: s["theta"].update(diffuse=torch.zeros(0, 3)), r"has shape \(0, 3\)"),
        (lambda s: s["theta"]["diffuse"].fill_(float("nan")), r"theta\['diffuse'\] holds NaN"),
        (lambda s: s["best_theta"]["shininess"].fill_(float("inf")), r"best_theta\['shininess'\] holds NaN or Inf"),
        (lambda s: s["theta"].update(diffuse=torch.zeros(1, 3, dtype=torch.int64)), "expected a floating tensor"),
        (lambda s: s["init_tables"].update(diffuse=torch.zeros(1)), r"init_tables\['diffuse'\] has shape"),
        (lambda s: s.update(loss_history=torch.zeros(2)), "as many finite values in 'loss_history'"),
        (lambda s: s.update(best_loss=float("nan")), "finite 'best_loss'"),
        (lambda s: s["optimizer"]["state"][0].update(exp_avg=torch.zeros(5)), "optimizer state 'exp_avg' has 5"),
        (lambda s: s["optimizer"]["state"][0]["exp_avg_sq"].fill_(float("nan")), "'exp_avg_sq' holds NaN"),
        (lambda s: s["optimizer"].update(param_groups=[]), "optimizer state does not fit this fit"),
    ])
    def test_damaged_contents(self, saved, edit, message):
        self._refused(saved, message, self._edited(saved, edit))

    def test_other_problem_is_refused(self, saved):
        g, lights, image, path = saved
        other = {"observed images": (image * 1.01, g, lights),
                 "geometry": (image, types.SimpleNamespace(normal=g.normal, position=g.position + 0.01, mask=g.mask),
                              lights),
                 "lights": (image, g, dataclasses.replace(lights, diffuse=lights.diffuse * 0.9))}
        for what, (im, gb, li) in other.items():
            with pytest.raises(ValueError, match="different problem") as info:
                fit(im, gb, li, resume=path, **(KW | {"steps": 5}))
            assert str(path) in str(info.value), what
        with pytest.raises(ValueError, match="different problem"):
            tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, ambient_light=AMBIENT, progress=False,
                                mask=g.mask & (g.position[:, :1] < 0), resume=path, **(KW | {"steps": 5}))

    def test_other_group_layout_is_refused(self, tmp_path):
        g, lights, _, image = sphere_scene(12)
        left = torch.where(g.position[:, :1] < 0, 0, 1)
        path = tmp_path / "ids.pt"
        fit(image, g, lights, groups=left, checkpoint=path, **KW)
        fit(image, g, lights, groups=left, resume=path, **(KW | {"steps": 4}))  # its own layout resumes
        with pytest.raises(ValueError, match="different problem"):
            fit(image, g, lights, groups=1 - left, resume=path, **(KW | {"steps": 4}))

    def test_normals(self, tmp_path):
        g, lights, view, images = stereo_scene(10, k=3)
        path = tmp_path / "normals.pt"
        kw = {"steps": 2, "progress": False, "mask": g.mask}
        tp.fit.recover_normals(images, lights, view, checkpoint=path, **kw)
        r = tp.fit.recover_normals(images, lights, view, resume=path, **(kw | {"steps": 3}))
        assert r.resumed_from == 2
        with pytest.raises(ValueError, match="different problem"):
            tp.fit.recover_normals(images * 1.01, lights, view, resume=path, **(kw | {"steps": 3}))
        state = torch.load(path, weights_only=True)
        state["theta"]["normal"] = state["theta"]["normal"][..., :5]
        torch.save(state, path)
        with pytest.raises(ValueError, match=r"theta\['normal'\] has shape \(1, 3, 10, 5\), expected \(1, 3, 10, 10\)"):
            tp.fit.recover_normals(images, lights, view, resume=path, **(kw | {"steps": 3}))

    def test_never_writes_unevaluated_or_nan_parameters(self, tmp_path):
        # The lights turn NaN after iteration 2; checkpoints are due after every iteration. Each written one must
        # hold parameters whose loss was evaluated finite, and resume on the intact problem.
        g, lights, _, image = sphere_scene(12)
        clean = lights
        lights = dataclasses.replace(lights, diffuse=lights.diffuse.clone())
        path = tmp_path / "ck.pt"

        def corrupt(iteration, loss, material):
            if iteration == 2:
                lights.diffuse.fill_(float("nan"))

        with pytest.warns(RuntimeWarning, match="fit stopped"):
            r = fit(image, g, lights, checkpoint=path, checkpoint_every=1, callback=corrupt, **(KW | {"steps": 9}))
        assert r.status == "nan"
        state = torch.load(path, weights_only=True)
        assert all(bool(torch.isfinite(t).all()) for t in state["theta"].values())
        assert state["iteration"] == 2
        resumed = fit(image, g, clean, resume=path, **(KW | {"steps": 4}))
        assert resumed.status != "nan" and math.isfinite(resumed.final_loss)
