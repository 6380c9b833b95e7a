"""tp.fit.FitOptions: the keywords fit_material and recover_normals share, given as one frozen object, act
exactly as the keywords do, and are checked alike."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from fitting_cases import fit, fit_with, sphere_scene, stereo_scene

import torchphong as tp


class TestFitOptions:
    # The keywords fit_material and recover_normals share, each with a value other than its default.
    TAIL = {"optimizer": "adam", "steps": 6, "lr": 0.03, "tol": 1e-6, "progress": False, "checkpoint_every": 2,
            "nan_policy": "mask"}

    def test_fields_are_the_keywords_of_both_fits(self):
        import inspect

        names = [f.name for f in dataclasses.fields(tp.fit.FitOptions)]
        assert names == ["optimizer", "steps", "lr", "tol", "progress", "callback", "checkpoint",
                         "checkpoint_every", "resume", "process_group", "nan_policy"]
        for fn in (tp.fit.fit_material, tp.fit.recover_normals):
            params = inspect.signature(fn).parameters
            assert set(names) | {"options"} <= set(params), fn.__name__
            assert all(params[n].kind is inspect.Parameter.KEYWORD_ONLY for n in names)

    def test_material_options_equal_keywords(self, tmp_path):
        g, lights, _, image = sphere_scene(16, noise=0.01)
        calls = {"keywords": [], "options": []}
        by_kw = fit(image, g, lights, **self.TAIL, checkpoint=tmp_path / "kw.pt",
                    callback=lambda i, v, m: calls["keywords"].append((i, v, m.diffuse.sum().item())))
        options = tp.fit.FitOptions(**self.TAIL, checkpoint=tmp_path / "opt.pt",
                                    callback=lambda i, v, m: calls["options"].append((i, v, m.diffuse.sum().item())))
        by_opt = fit_with(image, g, lights, options)
        assert by_opt.loss_history == by_kw.loss_history and len(by_kw.loss_history) == 6
        assert by_opt.final_loss == by_kw.final_loss and by_opt.optimizer == "adam"
        assert by_opt.tables.keys() == by_kw.tables.keys()
        assert all(torch.equal(by_opt.tables[q], by_kw.tables[q]) for q in by_kw.tables)
        assert calls["options"] == calls["keywords"] and len(calls["options"]) == 6
        kw_state, opt_state = (torch.load(tmp_path / f, weights_only=True) for f in ("kw.pt", "opt.pt"))
        assert kw_state["iteration"] == opt_state["iteration"] == 6
        # resume= in the options continues the fit as the keyword does
        more = dataclasses.replace(options, steps=9, resume=tmp_path / "opt.pt", checkpoint=None, callback=None)
        resumed = fit_with(image, g, lights, more)
        again = fit(image, g, lights, **(self.TAIL | {"steps": 9}), resume=tmp_path / "kw.pt")
        assert resumed.resumed_from == again.resumed_from == 6 and resumed.loss_history == again.loss_history

    def test_defaults_are_each_fits(self):
        g, lights, _, image = sphere_scene(16)
        none = tp.fit.FitOptions(steps=0, progress=False)
        assert fit_with(image, g, lights, none).optimizer == "lbfgs"
        assert fit_with(image, g, lights, none, loss="l1").optimizer == "adam"  # "auto": Adam for L1
        gs, slights, view, images = stereo_scene(16, k=3)
        assert tp.fit.recover_normals(images, slights, view, mask=gs.mask, options=none).optimizer == "lm"

    def test_normals_options_equal_keywords(self):
        g, lights, view, images = stereo_scene(16, k=4)
        tail = self.TAIL | {"optimizer": "lbfgs", "steps": 4}
        by_kw = tp.fit.recover_normals(images, lights, view, mask=g.mask, **tail)
        by_opt = tp.fit.recover_normals(images, lights, view, mask=g.mask, options=tp.fit.FitOptions(**tail))
        assert by_opt.loss_history == by_kw.loss_history and by_opt.optimizer == "lbfgs"
        assert torch.equal(by_opt.normal, by_kw.normal) and torch.equal(by_opt.material.diffuse,
                                                                         by_kw.material.diffuse)

    def test_options_and_keywords_together(self):
        g, lights, _, image = sphere_scene(16)
        with pytest.raises(TypeError, match=r"fit_material: got options= and the keyword\(s\) steps, lr"):
            fit(image, g, lights, options=tp.fit.FitOptions(), steps=3, lr=0.1)
        # progress=False is given explicitly by fit(); even a keyword equal to the default is refused
        with pytest.raises(TypeError, match="progress"):
            fit(image, g, lights, options=tp.fit.FitOptions(progress=False))
        gs, slights, view, images = stereo_scene(16, k=3)
        with pytest.raises(TypeError, match="recover_normals: .* callback"):
            tp.fit.recover_normals(images, slights, view, options=tp.fit.FitOptions(), callback=None)
        with pytest.raises(TypeError, match="options: expected torchphong.fit.FitOptions, got dict"):
            tp.fit.recover_normals(images, slights, view, options={"steps": 3})

    @pytest.mark.parametrize("field, value, error, message", [
        ("optimizer", "sgd", ValueError, "optimizer: expected one of 'auto', 'lbfgs', 'adam', got 'sgd'"),
        ("steps", -1, ValueError, "steps: expected >= 0, got -1"),
        ("steps", 2.5, TypeError, "steps: expected an int, got float"),
        ("nan_policy", "drop", ValueError, "nan_policy: expected one of 'raise', 'mask', got 'drop'"),
    ])
    def test_validation(self, field, value, error, message):
        g, lights, _, image = sphere_scene(16)
        with pytest.raises(error) as by_kw:
            fit(image, g, lights, **{field: value})
        with pytest.raises(error) as by_opt:
            fit_with(image, g, lights, tp.fit.FitOptions(**{field: value}))
        assert str(by_kw.value) == str(by_opt.value) == message

    def test_validation_normals(self):
        g, lights, view, images = stereo_scene(16, k=3)
        for options in (tp.fit.FitOptions(optimizer="auto"), tp.fit.FitOptions(steps=-2)):
            with pytest.raises(ValueError) as by_opt:
                tp.fit.recover_normals(images, lights, view, options=options)
            with pytest.raises(ValueError) as by_kw:
                tp.fit.recover_normals(images, lights, view, optimizer=options.optimizer or "adam",
                                       steps=options.steps)
            assert str(by_opt.value) == str(by_kw.value)
        assert str(by_opt.value) == "steps: expected >= 0, got -2"
        with pytest.raises(ValueError, match="optimizer: expected one of 'lm', 'lbfgs', 'adam', got 'auto'"):
            tp.fit.recover_normals(images, lights, view, optimizer="auto")

    def test_frozen(self):
        options = tp.fit.FitOptions(steps=3)
        with pytest.raises(dataclasses.FrozenInstanceError):
            options.steps = 4
        assert dataclasses.replace(options, lr=0.1) == tp.fit.FitOptions(steps=3, lr=0.1)
