"""Recipes: TOML files of sections merged over defaults declared next to the code that uses them."""

from __future__ import annotations

import copy
from pathlib import Path

from model.config import read_toml, unknown_keys_message


class RecipeError(ValueError):
    """A recipe with a section or key the code does not know."""


def merge_recipe(defaults: dict, path: Path, checked_elsewhere: tuple = ()) -> dict:
    """defaults updated section by section from the TOML at path. Unknown sections are errors, and so are
    unknown keys, except in the sections named in checked_elsewhere (their own make_config checks them)."""
    recipe = copy.deepcopy(defaults)
    given = read_toml(path)   # its errors name the file
    for section, values in given.items():
        if section not in recipe:
            raise RecipeError(f"{path}: unknown section [{section}]; known: {sorted(recipe)}")
        if section not in checked_elsewhere:
            message = unknown_keys_message(values, recipe[section], f"[{section}]")
            if message:
                raise RecipeError(f"{path}: {message}")
        recipe[section].update(values)
    return recipe
