"""``MaterialFit.seconds`` and ``NormalFit.seconds`` count the whole call, from entry to return.

Work that takes time on first use sits at both ends of the refinement: the optimiser's construction (its first
use imports ``torch._dynamo``, seconds on a cold process) and the uncertainty after it. Each is slowed here by a
known delay, so that the relation to a wall clock around the call is checked, not a speed.
"""

from __future__ import annotations

import time

import torch
from fitting_cases import fit, sphere_scene, stereo_scene

import torchphong as tp
import torchphong.fit.material_fit as material_fit
import torchphong.fit.optimization as optimization

DELAY = 0.25  # seconds added to each slowed phase


def _slowed(monkeypatch, module, name):
    inner = getattr(module, name)

    def slow(*args, **kwargs):
        time.sleep(DELAY)
        return inner(*args, **kwargs)

    monkeypatch.setattr(module, name, slow)


def _timed(call):
    start = time.perf_counter()
    result = call()
    return result, time.perf_counter() - start


def _counts_the_call(seconds: float, outer: float, before: float = 0.0) -> None:
    # Only the call's own entry and return lie outside; 2 % and 50 ms leave room for those on a loaded machine
    # (a phase left out misses at least DELAY).
    assert 0.98 * outer - 0.05 <= seconds - before <= outer


class TestSeconds:
    def test_material_fit(self, monkeypatch, tmp_path):
        _slowed(monkeypatch, optimization, "_make_optimizer")
        _slowed(monkeypatch, material_fit, "_add_uncertainty")
        g, lights, _, image = sphere_scene(12)
        kw = {"init": "constant", "optimizer": "adam"}
        path = tmp_path / "ck.pt"
        first, outer = _timed(lambda: fit(image, g, lights, steps=3, checkpoint=path, **kw))
        _counts_the_call(first.seconds, outer)
        assert outer >= 2 * DELAY  # both slowed phases ran inside the call
        # Resumed: this call's seconds on top of those the checkpoint recorded (its call's, up to the end of
        # the refinement).
        recorded = torch.load(path, weights_only=True)["seconds"]
        assert recorded <= first.seconds
        second, outer = _timed(lambda: fit(image, g, lights, steps=5, resume=path, **kw))
        _counts_the_call(second.seconds, outer, recorded)

    def test_recover_normals(self, monkeypatch):
        _slowed(monkeypatch, optimization, "_make_optimizer")
        g, lights, view, images = stereo_scene(8)
        result, outer = _timed(lambda: tp.fit.recover_normals(images, lights, view, mask=g.mask, steps=2, polish=0,
                                                               optimizer="adam", progress=False))
        _counts_the_call(result.seconds, outer)

