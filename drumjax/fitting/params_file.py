"""Reading a params.json written by `drumjax fit`, and applying its values to a model by the
fit's own parameter map (`drumjax predict --params`)."""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp

from ..errors import InputError, read_text
from ..flow import FlowError, check_rheology

__all__ = ["read_params", "apply_params", "default_condition"]


def read_params(path) -> dict:
    """A params.json written by ``drumjax fit``, checked for the keys ``predict`` needs; its
    path is kept under ``"_path"``."""
    path = Path(path)
    text = read_text(path, "params.json")
    try:
        rec = json.loads(text)
        for key in ("parametrisation", "fixed", "values"):
            if key not in rec:
                raise KeyError(key)
        pz = rec["parametrisation"]
        for key in (
            "conditions",
            "lambda_knots",
            "lambda_min",
            "surface_velocity",
            "us_knots",
            "share_lambda",
        ):
            if key not in pz:
                raise KeyError(f"parametrisation.{key}")
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON: {exc}") from None
    except (KeyError, TypeError) as exc:
        raise InputError(f"{path}: not a drumjax params.json (no key {exc})") from None
    from .parameters import Parametrisation

    try:
        # Its parameters must make a parametrisation (a pinned one cannot be free, say).
        Parametrisation.from_dict(pz)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: parametrisation: {exc}") from None
    rec["_path"] = str(path)
    return rec


def default_condition(rec):
    """The condition whose own values a params.json record applies without one named: its
    only condition, unless u_s comes from a law (then the model's own drum is predicted)."""
    from .parameters import LAW_SURFACES

    pz = rec["parametrisation"]
    conds = pz["conditions"]
    return conds[0] if len(conds) == 1 and pz["surface_velocity"] not in LAW_SURFACES else None


def apply_params(model, params_path, condition=None):
    """``model`` with the fitted values of a params.json applied by the fit's own parameter
    map (:meth:`Parametrisation.apply`): the material-level ones (k_D, k_p, shared Λ) always,
    the condition-level ones (u_s, Λ, fill) of ``condition`` when given (or of the only
    condition, unless u_s comes from a law: then ``model``'s own drum condition is predicted).
    Returns (model, names applied)."""
    from .parameters import Parametrisation

    rec = read_params(params_path) if not isinstance(params_path, dict) else params_path
    path = rec["_path"]
    par = Parametrisation.from_dict(rec["parametrisation"])
    conds = par.conditions
    if condition is None:
        condition = default_condition(rec)
    if condition is not None and condition not in conds:
        raise InputError(
            f"{path}: --condition {condition!r}: no such condition in the fit ({', '.join(conds)})"
        )
    vals = {k: jnp.asarray(v) for k, v in {**rec["fixed"], **rec["values"]}.items()}
    applied, names = par.apply(vals, model, condition)
    try:
        # A law carried to a new drum can leave its range there (a ξ outside μ(I)'s).
        check_rheology(applied.flow)
    except FlowError as exc:
        where = f"condition {condition!r}" if condition else "this drum"
        raise InputError(f"{path}: the fitted values applied to {where}: {exc}") from None
    return applied, names
