"""Finding a recipe: by a registered name, a preset of one, or a module path.

A recipe is a module with ``build(config, *, progress) -> reshil.train.Setup``, optional
``DEFAULTS`` (its values over ``TrainConfig``'s) and optional ``PRESETS`` (named sets of
values over its own). Packages register theirs as entry points of the group
``reshil.recipes`` (reshil's own are ``reshil_recipes.*``, declared in its
``pyproject.toml``), so the library never imports a recipe by name; a module nobody
registered is found by its import path::

    reshil train res_hil seed=1              # a registered recipe
    reshil train res_hil_no_bc               # a preset of one
    reshil train my_pkg.my_recipe seed=1     # any importable module with build()
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata
from types import ModuleType

GROUP = "reshil.recipes"


class _NoSuchModule(ValueError):
    """No module at that path (as opposed to a module that is not a recipe)."""


def registered() -> dict[str, str]:
    """Registered recipe names and the modules that hold them."""
    return {entry.name: entry.value for entry in importlib.metadata.entry_points(group=GROUP)}


def load(module_path: str) -> ModuleType:
    """The recipe module at ``module_path``, checked to be one."""
    try:
        module = importlib.import_module(module_path)
    except ModuleNotFoundError as error:
        if error.name is not None and module_path.startswith(error.name):
            raise _NoSuchModule(f"no recipe module {module_path!r} can be imported "
                                f"({error})") from None
        raise  # the recipe itself imports something missing: its own error
    if not callable(getattr(module, "build", None)):
        raise ValueError(f"{module_path} is not a recipe: it has no build(config, *, "
                         "progress) function")
    defaults = getattr(module, "DEFAULTS", {})
    if not isinstance(defaults, dict):
        raise ValueError(f"{module_path}.DEFAULTS must be a dict of config values")
    return module


def _presets() -> dict[str, tuple[ModuleType, dict]]:
    presets = {}
    for module_path in registered().values():
        module = load(module_path)
        for name, values in getattr(module, "PRESETS", {}).items():
            presets[name] = (module, {**getattr(module, "DEFAULTS", {}), **values})
    return presets


def recipe_names() -> list[str]:
    """Each registered recipe, followed by its presets."""
    names = []
    for name, module_path in registered().items():
        names += [name, *getattr(load(module_path), "PRESETS", {})]
    return names


def resolve(name: str) -> tuple[ModuleType, dict]:
    """(the recipe module that builds ``name``, its config values over ``TrainConfig``'s).

    Example:
        >>> module, values = resolve("res_hil_no_bc")
        >>> module.__name__, values
        ('reshil_recipes.res_hil', {'td3.lambda_bc': 0.0})
    """
    table = registered()
    if name in table:
        module = load(table[name])
        return module, dict(getattr(module, "DEFAULTS", {}))
    presets = _presets()
    if name in presets:
        module, values = presets[name]
        return module, dict(values)
    try:
        module = load(name)
    except _NoSuchModule:
        close = difflib.get_close_matches(name, recipe_names(), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown recipe {name!r}{hint}; recipes: "
                         f"{', '.join(recipe_names())}, or a module path "
                         "(my_pkg.my_recipe)") from None
    return module, dict(getattr(module, "DEFAULTS", {}))
