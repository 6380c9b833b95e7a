"""The ``(model, lambda_form, squarings)`` cases that the tests of tp.shade's values and gradients run over.

Beside ``conftest.model_cases()`` (one case per model, then one per lambda form), these hold every lambda form of
the fast approximation at each of 0, 3 and 5 squarings, with a readable test id per case.
"""

from __future__ import annotations

import torchphong as tp

__all__ = ["FAST_FORMS", "MODEL_CASES", "MODEL_IDS"]

FAST_FORMS = [("phong-fast", f, n) for f in tp.LAMBDA_FORMS for n in (0, 3, 5)]
# Every model of tp.MODELS, with every lambda form and several squarings for the fast approximation.
MODEL_CASES = [case for m in tp.MODELS for case in (FAST_FORMS if m == "phong-fast" else [(m, "dot", 3)])]
MODEL_IDS = [f"{m}-{f}-{n}" for m, f, n in MODEL_CASES]
