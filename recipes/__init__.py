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

from types import ModuleType

from . import res_hil

RECIPES: dict[str, ModuleType] = {"res_hil": res_hil}


def _presets() -> dict[str, tuple[ModuleType, dict]]:
    presets = {}
    for module in RECIPES.values():
        for name, values in getattr(module, "PRESETS", {}).items():
            presets[name] = (module, {**module.DEFAULTS, **values})
    return presets


def recipe_names() -> list[str]:
    return [*RECIPES, *_presets()]


def resolve(name: str) -> tuple[ModuleType, dict]:
    """(the recipe module that builds ``name``, its config values over TrainConfig's)."""
    if name in RECIPES:
        return RECIPES[name], dict(RECIPES[name].DEFAULTS)
    presets = _presets()
    if name in presets:
        return presets[name]
    raise ValueError(f"unknown recipe {name!r}; recipes: {', '.join(recipe_names())}")
