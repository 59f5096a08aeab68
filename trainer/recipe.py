"""Training recipes: TOML files that say which TrainConfig fields differ from their defaults.

A recipe is a name in ``trainer/recipes/`` (``paper``, ``shipped``) or a path to a ``.toml`` file.
Its top-level keys are TrainConfig fields (trainer/fit.py); the tables ``[fitness]``, ``[vae]`` and
``[randomisation]`` set the nested configs (trainer/fitness.py, trainer/vae.py, trainer/writer.py),
whose fields are documented beside their definitions. A table ``[digit.D]`` of the same shape applies
to digit D only, after the common keys; ``sets`` (``"key=value"``, dotted for the nested configs:
``"fitness.alpha=0.4"``) apply last. ``digit`` itself is chosen by the caller, never by the recipe.

Every problem raises RecipeError with one line naming the recipe and the key.
"""

from __future__ import annotations

import math
import tomllib
import typing
from collections.abc import Mapping, Sequence
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from typing import Any

RECIPES_DIR = Path(__file__).resolve().parent / "recipes"
NESTED = ("fitness", "vae", "randomisation")
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


class RecipeError(ValueError):
    """A recipe file or a --set override is unusable; the message names the key and what to change."""


def recipe_names() -> list[str]:
    return sorted(p.stem for p in RECIPES_DIR.glob("*.toml"))


def recipe_path(recipe: str | Path) -> Path:
    """The file of a recipe name (trainer/recipes/NAME.toml) or of a path ending in .toml."""
    text = str(recipe)
    p = Path(text) if text.endswith(".toml") else RECIPES_DIR / f"{text}.toml"
    if not p.is_file():
        known = ", ".join(recipe_names())
        raise RecipeError(f"recipe {text!r} not found ({p} does not exist); use one of {known} or a path to a .toml")
    return p


def read_recipe(recipe: str | Path) -> dict[str, Any]:
    """The parsed TOML of a recipe (no validation beyond the syntax)."""
    p = recipe_path(recipe)
    try:
        return tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise RecipeError(f"recipe {p.name}: not valid TOML ({' '.join(str(e).split())})") from None


def load_recipe(recipe: str | Path, digit: int, sets: Sequence[str] = ()):
    """The TrainConfig of ``digit`` under ``recipe``: defaults, common keys, ``[digit.D]``, then ``sets``."""
    from .fit import TrainConfig

    if isinstance(digit, bool) or not isinstance(digit, int) or not 0 <= digit <= 9:
        raise RecipeError(f"digit must be 0..9, got {digit!r}")
    doc = read_recipe(recipe)
    name = f"recipe {recipe_path(recipe).name}"
    per_digit = doc.pop("digit", {})
    if not isinstance(per_digit, dict):
        raise RecipeError(f"{name}: digit is not a recipe key (choose it with --digit); per-digit keys go in [digit.D]")
    if not all(k in {str(d) for d in range(10)} for k in per_digit):
        raise RecipeError(f"{name}: 'digit' must hold tables [digit.0] .. [digit.9] only")
    flat = {k: (v, name) for k, v in _flatten(doc, name).items()}
    where = f"{name} [digit.{digit}]"
    flat.update({k: (v, where) for k, v in _flatten(per_digit.get(str(digit), {}), where).items()})
    for item in sets:
        key, value = parse_set(item)
        flat[key] = (value, "--set")
    return apply(TrainConfig(digit=digit), flat, f"{name}, digit {digit}")


def parse_set(item: str) -> tuple[str, str]:
    """``"key=value"`` -> (key, value text); the text is typed against the field in ``apply``."""
    key, eq, value = item.partition("=")
    if not eq or not key.strip():
        raise RecipeError(f"--set takes KEY=VALUE (e.g. fitness.alpha=0.4), got {item!r}")
    return key.strip(), value.strip()


def _flatten(table: Mapping[str, Any], where: str, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            if prefix or k not in NESTED:
                raise RecipeError(f"{where}: {key} is a table, but only {', '.join(NESTED)} and digit.D are")
            out.update(_flatten(v, where, f"{k}."))
        else:
            out[key] = v
    return out


def apply(cfg, flat: Mapping[str, tuple[Any, str]], context: str):
    """``cfg`` with dotted keys replaced: ``flat`` maps key -> (value, where it was set). Each value is
    checked against its field's type, then the configs' own checks run; errors name the key."""
    from .fit import FitError

    top: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, (value, where) in flat.items():
        part, dot, name = key.partition(".")
        if key == "digit":
            raise RecipeError(f"{where}: digit is not a recipe key; choose the digit with --digit")
        if dot:
            if part not in NESTED:
                raise RecipeError(f"{where}: unknown key {key!r}; nested keys start with {', '.join(NESTED)}")
            nested.setdefault(part, {})[name] = _typed(getattr(cfg, part), name, value, key, where)
        else:
            if part in NESTED:
                raise RecipeError(f"{where}: {key} is a table; set its fields as {key}.NAME")
            top[part] = _typed(cfg, part, value, key, where)
    for part, kw in nested.items():
        try:
            top[part] = replace(getattr(cfg, part), **kw)
        except ValueError as e:
            raise RecipeError(f"{context}: {part}.{_one_line(e)}") from None
    try:
        return replace(cfg, **top)
    except (FitError, ValueError) as e:
        raise RecipeError(f"{context}: {_one_line(e)}") from None


def apply_sets(cfg, sets: Sequence[str]):
    """``cfg`` with ``"key=value"`` overrides applied (as load_recipe applies its ``sets``)."""
    return apply(cfg, {k: (v, "--set") for k, v in map(parse_set, sets)}, f"digit {cfg.digit}")


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _typed(obj, name: str, value: Any, key: str, where: str) -> Any:
    hints = typing.get_type_hints(type(obj))
    if name not in {f.name for f in fields(obj)}:
        known = ", ".join(f.name for f in fields(obj) if not is_dataclass(getattr(obj, f.name)) and f.name != "digit")
        raise RecipeError(f"{where}: unknown key {key!r} (known: {known})")
    kind = hints[name]
    if isinstance(value, str) and kind is not str:
        value = _from_text(kind, value, key, where)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not kind:
        raise RecipeError(f"{where}: {key} must be {kind.__name__}, got {value!r}")
    if kind is float and not math.isfinite(value):
        raise RecipeError(f"{where}: {key} must be a finite number, got {value!r}")
    return value


def _from_text(kind: type, text: str, key: str, where: str) -> Any:
    try:
        if kind is bool:
            low = text.lower()
            if low not in _TRUE + _FALSE:
                raise ValueError
            return low in _TRUE
        return kind(text)
    except ValueError:
        raise RecipeError(f"{where}: {key} must be {kind.__name__}, got {text!r}") from None


def differences(cfg, skip: Sequence[str] = ("digit", "threads", "progress")) -> dict[str, Any]:
    """The dotted keys of ``cfg`` that differ from TrainConfig's defaults (what a recipe sets)."""
    from .fit import TrainConfig

    base = TrainConfig(digit=cfg.digit)
    out: dict[str, Any] = {}
    for f in fields(cfg):
        if f.name in skip:
            continue
        v, b = getattr(cfg, f.name), getattr(base, f.name)
        if is_dataclass(v):
            out.update({f"{f.name}.{g.name}": getattr(v, g.name) for g in fields(v)
                        if getattr(v, g.name) != getattr(b, g.name)})
        elif v != b:
            out[f.name] = v
    return out
