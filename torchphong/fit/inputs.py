"""The checks of the fits' inputs, under the names the fits import them by.

Every input check of the package lives in :mod:`torchphong._checks`; the fits' (shapes, options, masks,
visibility and non-finite observations) are defined there with the others and named here for the fit modules.
"""

from __future__ import annotations

from .._checks import (
    NAN_POLICIES,
    check_choice,
    check_mask,
    check_observed,
    check_steps,
    check_visibility,
    finite_weight,
)

__all__ = ["NAN_POLICIES", "check_choice", "check_observed", "check_mask", "check_visibility", "finite_weight",
           "check_steps"]
