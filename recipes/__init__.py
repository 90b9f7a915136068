"""Recipes: one short wiring file per method, and presets over them (installed as
``reshil_recipes``).

    >>> from reshil_recipes import recipe_names, resolve
    >>> "res_hil_no_bc" in recipe_names()
    True
    >>> module, values = resolve("res_hil_no_bc")
    >>> module.__name__, values
    ('reshil_recipes.res_hil', {'lambda_bc': 0.0})
"""

from __future__ import annotations

import difflib
from types import ModuleType

from . import act, hil_serl, res_hil, resfit

RECIPES: dict[str, ModuleType] = {"res_hil": res_hil, "act": act, "resfit": resfit,
                                  "hil_serl": hil_serl}


def _presets() -> dict[str, tuple[ModuleType, dict]]:
    presets = {}
    for module in RECIPES.values():
        for name, values in getattr(module, "PRESETS", {}).items():
            presets[name] = (module, {**module.DEFAULTS, **values})
    return presets


def recipe_names() -> list[str]:
    """Each recipe, followed by its presets."""
    return [name for recipe, module in RECIPES.items()
            for name in (recipe, *getattr(module, "PRESETS", {}))]


def resolve(name: str) -> tuple[ModuleType, dict]:
    """(the recipe module that builds ``name``, its config values over TrainConfig's)."""
    if name in RECIPES:
        return RECIPES[name], dict(RECIPES[name].DEFAULTS)
    presets = _presets()
    if name in presets:
        return presets[name]
    close = difflib.get_close_matches(name, recipe_names(), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ValueError(f"unknown recipe {name!r}{hint}; recipes: {', '.join(recipe_names())}")
