"""Recipes: one short wiring file per method, and presets over them (installed as
``reshil_recipes``). Each is registered in ``pyproject.toml`` as an entry point of
``reshil.recipes``, which is how ``reshil train NAME`` finds it (``reshil.recipes``), and
each runs as a script too: ``python -m reshil_recipes.res_hil key=value ...``.

    >>> from reshil.recipes import recipe_names
    >>> [name for name in recipe_names() if name.startswith("res_hil")]
    ['res_hil', 'res_hil_no_zero_init', 'res_hil_no_shaping', 'res_hil_no_bc']
"""
