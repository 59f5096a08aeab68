"""A sweep spec (TOML): recipes x digits x seeds x an optional grid of overrides -> a list of tasks.

    storage = "runs/sweeps/seeds"     # every task's run directory lives here (relative: to the current
                                      # directory, made when missing; absolute: shared storage on a cluster,
                                      # whose parent must exist)
    recipes = ["shipped"]             # names in trainer/recipes/ or .toml paths (relative to the spec)
    digits = [0, 1, 2]
    seeds = [0, 1, 2, 3, 4]
    [set]                             # overrides of every task, applied after the recipe's per-digit table
    generations = 600
    [grid]                            # optional: one variant per combination
    "fitness.alpha" = [0.2, 0.4]
    [variants.eq20]                   # optional: named variants (times the grid), each a table of overrides;
    label = "Eq. 20"                  # its row name in the ablation index (default: the key),
    replaces = "seedeq20_300"         # the hand-run index row(s) this one takes the place of (optional),
    recipe = "paper"                  # only under this one of the recipes (optional),
    digits = [2, 3]                   # a subset of the digits (default: all), and
    "fitness.name" = "eq20"           # overrides, "D:key" for digit D only
    title = "..."                     # (top level, optional) the ablation index section this sweep's rows form
    note = "..."                      #   (cal-train sweep SPEC --eval --index report/ablations.json)

Everything is checked here, before any task starts: a bad spec raises SweepError with one line
naming the key and what to do. A task's run directory is ``<storage>/<recipe>[/<variant>]/seed_<S>/digit_<D>``,
so ``cal-train export --runs <storage>/<recipe>/seed_<S>`` exports a sweep's models as they are.
"""

from __future__ import annotations

import itertools
import json
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

SPEC_KEYS = ("storage", "recipes", "digits", "seeds", "set", "grid", "variants", "title", "note")
RECORD = "sweep_task.json"  # written last by a finished task (trainer/sweep/task.py)


class SweepError(ValueError):
    """A bad sweep spec or storage; the one-line message names the key and the remedy."""


@dataclass(frozen=True)
class Task:
    """One fit of a sweep: everything a worker needs, picklable, paths absolute."""

    name: str  # "<recipe>[/<variant>]/seed_S/digit_D", unique in the sweep
    recipe: str
    digit: int
    seed: int
    overrides: tuple[tuple[str, str], ...]  # the grid point (key, value text); the [set] table is in cfg
    cfg: Any  # trainer.fit.TrainConfig, progress off
    out: Path  # fit(cfg, out) writes out/digit_D

    @property
    def run_dir(self) -> Path:
        return self.out / f"digit_{self.digit}"

    @property
    def threads(self) -> int:
        return self.cfg.threads


    variant: str = ""  # "<variant key>[_<grid point>]", the directory level under the recipe ("" for none)
    label: str = ""  # the row name of the variant in an ablation index
    replaces: tuple[str, ...] = ()  # index rows (variant keys) this variant's row takes the place of

    @property
    def row_key(self) -> str:
        """Which index row this task belongs to: recipe, variant and seed (the digits of a row share it)."""
        return str(Path(self.name).parent)


@dataclass(frozen=True)
class Spec:
    path: Path
    storage: Path
    tasks: tuple[Task, ...]
    title: str = ""
    note: str = ""


def storage_path(value: object, where: str) -> Path:
    """A path or file:// URI whose parent exists (an unmounted share must not become a local folder)."""
    if not isinstance(value, str) or not value.strip():
        raise SweepError(f"{where} has no checkpoint storage: add storage = \"PATH\" (a directory every worker "
                         "can reach, e.g. an NFS mount on a cluster) or pass --storage PATH")
    url = urlparse(value)
    if url.scheme == "file":
        value = unquote(url.path)
    elif url.scheme and len(url.scheme) > 1:  # (one letter would be a Windows drive)
        raise SweepError(f"storage {value!r}: scheme {url.scheme}:// is not supported; give a path or file:// URI "
                         "of a shared filesystem mounted at the same place on every worker")
    given = Path(value).expanduser()
    p = given.resolve()
    # an absolute path names a mount, which must be there; a relative one is made under the current directory
    if given.is_absolute() and not p.parent.is_dir():
        raise SweepError(f"storage {p}: its parent directory {p.parent} does not exist; mount or create it first")
    if p.exists() and not p.is_dir():
        raise SweepError(f"storage {p} is not a directory; give a directory")
    return p


def _int_list(spec: dict, key: str, lo: int, hi: int | None) -> list[int]:
    v = spec.get(key)
    if not isinstance(v, list) or not v or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
        raise SweepError(f"spec key {key!r} must be a non-empty list of integers, e.g. {key} = [0, 1]")
    bad = [x for x in v if x < lo or (hi is not None and x > hi)]
    if bad:
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise SweepError(f"spec key {key!r}: {bad[0]} is out of range ({key} must be {rng})")
    if len(set(v)) != len(v):
        raise SweepError(f"spec key {key!r} lists a value twice: {v}")
    return v


def value_text(key: str, v: object) -> str:
    """A TOML scalar as the recipe loader's KEY=VALUE text."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float | str):
        return str(v)
    raise SweepError(f"override {key!r}: {v!r} is not a number, string or boolean")


def _table(spec: dict, key: str) -> dict:
    v = spec.get(key, {})
    if not isinstance(v, dict):
        raise SweepError(f"spec key {key!r} must be a table ([{key}])")
    return _flatten(v)


def _flatten(t: dict, prefix: str = "") -> dict:
    """{"fitness": {"alpha": 1}} (TOML's reading of fitness.alpha = 1 unquoted) -> {"fitness.alpha": 1}."""
    out = {}
    for k, v in t.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _variants(grid: dict) -> list[tuple[tuple[str, str], ...]]:
    for key, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise SweepError(f"grid key {key!r} must be a non-empty list of values, e.g. {key!r} = [0.2, 0.4]")
    keys = sorted(grid)
    texts = [[value_text(k, v) for v in grid[k]] for k in keys]
    for k, t in zip(keys, texts, strict=True):
        if any("/" in x or x.startswith(".") for x in t):
            raise SweepError(f"grid key {k!r}: a value names a directory, so it may not hold '/' or start with '.'")
    for k, t in zip(keys, texts, strict=True):
        if len(set(t)) != len(t):
            raise SweepError(f"grid key {k!r} lists a value twice: {grid[k]}")
    return [tuple(zip(keys, combo, strict=True)) for combo in itertools.product(*texts)]


def _named_variants(spec: dict, digits: list[int], recipes: list[str]) -> list[tuple]:
    """[variants.KEY] tables -> (key, label, digits, replaces, recipe or None, {override: value}); one unnamed
    variant without any."""
    table = spec.get("variants")
    if table is None:
        return [("", "", digits, (), None, {})]
    if not isinstance(table, dict) or not table or not all(isinstance(v, dict) for v in table.values()):
        raise SweepError("spec key 'variants' must hold tables, e.g. [variants.eq20] with \"fitness.name\" = \"eq20\"")
    out = []
    for key, body in table.items():
        if "/" in key or key.startswith(".") or "=" in key:
            raise SweepError(f"variant {key!r}: a variant key names a directory; use letters, digits, '_' or '-'")
        body = dict(body)
        label = body.pop("label", key)
        if not isinstance(label, str):
            raise SweepError(f"variant {key!r}: label must be a string")
        sub = _int_list({"digits": body.pop("digits")}, "digits", 0, 9) if "digits" in body else digits
        if set(sub) - set(digits):
            raise SweepError(f"variant {key!r}: digits {sorted(set(sub) - set(digits))} are not in the spec's digits")
        rep = body.pop("replaces", [])
        rep = [rep] if isinstance(rep, str) else rep
        if not isinstance(rep, list) or not all(isinstance(r, str) for r in rep):
            raise SweepError(f"variant {key!r}: replaces must name index rows, e.g. replaces = \"seed300\"")
        recipe = body.pop("recipe", None)
        if recipe is not None and recipe not in recipes:
            raise SweepError(f"variant {key!r}: recipe {recipe!r} is not one of the spec's recipes {recipes}")
        out.append((key, label, sub, tuple(rep), recipe, _flatten(body)))
    return out


def _digit_sets(overrides: dict, digit: int, where: str) -> list[str]:
    """KEY=VALUE texts of one variant for ``digit``: plain keys, and "D:key" ones of this digit."""
    out = []
    for k, v in overrides.items():
        d, sep, rest = k.partition(":")
        if sep and not (d.isdigit() and 0 <= int(d) <= 9):
            raise SweepError(f"{where}: override {k!r}: a per-digit key is D:key with D in 0..9")
        if not sep or int(d) == digit:
            out.append(f"{rest if sep else k}={value_text(k, v)}")
    return out


def _recipe_ref(name: object, base: Path) -> tuple[str, str | Path]:
    """(label used in task names, what load_recipe is given)."""
    if not isinstance(name, str) or not name:
        raise SweepError(f"spec key 'recipes' must list recipe names or .toml paths, got {name!r}")
    if name.endswith(".toml"):
        p = (base / name).resolve()
        if not p.is_file():
            raise SweepError(f"recipe file {p} does not exist; fix the path in 'recipes' (relative to the spec)")
        return p.stem, p
    return name, name


def load_spec(path: Path | str, storage: str | None = None, only_digits: list[int] | None = None) -> Spec:
    """Parse and validate the spec at ``path``; every task's TrainConfig is built (and so checked) here.
    ``only_digits``: keep the tasks of these digits (each must be one of the spec's)."""
    path = Path(path)
    spec = _read(path)
    root = storage_path(storage if storage is not None else spec.get("storage"), f"spec {path}")
    recipes = spec.get("recipes")
    if not isinstance(recipes, list) or not recipes:
        raise SweepError("spec key 'recipes' must be a non-empty list, e.g. recipes = [\"paper\"]")
    refs = [_recipe_ref(r, path.parent) for r in recipes]
    if len({label for label, _ in refs}) != len(refs):
        raise SweepError(f"spec key 'recipes' names one recipe twice: {recipes}")
    digits = _int_list(spec, "digits", 0, 9)
    if only_digits is not None:
        digits = _only(spec, digits, only_digits)
    seeds = _int_list(spec, "seeds", 0, None)
    fixed, grid = _overrides(spec)
    texts = _texts(spec)
    sets = [f"{k}={value_text(k, v)}" for k, v in fixed.items()]
    named = _named_variants(spec, digits, recipes)
    tasks = []
    for (raw, (label, ref)), (vkey, vlabel, vdigits, vrep, vrecipe, vsets), variant in itertools.product(
            zip(recipes, refs, strict=True), named, _variants(grid)):
        if vrecipe is not None and vrecipe != raw:
            continue
        gname = "_".join(f"{k}={v}" for k, v in variant)
        vname = "_".join(x for x in (vkey, gname) if x)
        row = ", ".join(x for x in (label if len(refs) > 1 and vrecipe is None else "", vlabel,
                                    ", ".join(f"{k}={v}" for k, v in variant)) if x) or label
        for seed, digit in itertools.product(seeds, vdigits):
            where = f"recipe {label}" + (f", variant {vkey}" if vkey else "") + f", digit {digit}"
            cfg = _task_config(ref, digit, [*sets, *_digit_sets(vsets, digit, where),
                                            *(f"{k}={v}" for k, v in variant), f"seed={seed}"], where)
            out = root / label / vname / f"seed_{seed}" if vname else root / label / f"seed_{seed}"
            name = str(out.relative_to(root) / f"digit_{digit}")
            tasks.append(Task(name, label, digit, seed, variant, cfg, out, vname, row, vrep))
    for t in tasks:
        check_finished_matches(t)
    return Spec(path.resolve(), root, tuple(tasks), texts["title"], texts["note"])


def _only(spec: dict, digits: list[int], only: list[int]) -> list[int]:
    """The spec narrowed to the digits ``only`` (cal-train sweep --digits), its variants' digits too."""
    if set(only) - set(digits) or not only:
        raise SweepError(f"--digits {only}: the spec trains digits {digits}; choose among them")
    spec["digits"] = digits = [d for d in digits if d in only]
    if isinstance(spec.get("variants"), dict):
        spec["variants"] = {k: {**v, "digits": [d for d in v.get("digits", digits) if d in only]}
                            for k, v in spec["variants"].items() if any(d in only for d in v.get("digits", digits))}
    return digits


def _texts(spec: dict) -> dict[str, str]:
    texts = {"title": spec.get("title", ""), "note": spec.get("note", "")}
    for k, v in texts.items():
        if not isinstance(v, str):
            raise SweepError(f"spec key {k!r} must be a string")
    return texts


def _read(path: Path) -> dict:
    try:
        spec = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"sweep spec {path} does not exist; give a .toml file (examples in trainer/sweeps/)") from None
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"sweep spec {path} is not valid TOML: {e}") from None
    unknown = sorted(set(spec) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(f"spec {path}: unknown key {unknown[0]!r}; the keys are {', '.join(SPEC_KEYS)}")
    return spec


def _overrides(spec: dict) -> tuple[dict, dict]:
    """The [set] and [grid] tables: neither may set what the sweep sets, nor both the same key."""
    fixed = _table(spec, "set")
    grid = _table(spec, "grid")
    for k in ("seed", "digit", "progress"):
        if k in fixed or k in grid:
            raise SweepError(f"override {k!r} is set by the sweep itself; use the spec's digits/seeds lists instead")
    both = sorted(set(fixed) & set(grid))
    if both:
        raise SweepError(f"override {both[0]!r} is both in [set] and [grid]; keep it in one")
    return fixed, grid


def _task_config(ref, digit: int, sets: list[str], where: str):
    from trainer.recipe import RecipeError, load_recipe

    try:
        cfg = load_recipe(ref, digit, sets)
    except (RecipeError, ValueError) as e:
        raise SweepError(f"{where}: {' '.join(str(e).split())}") from None
    return replace(cfg, progress=False)


def comparable_config(cfg: Any) -> dict:
    """The config as JSON would hold it, without the fields a resume may change."""
    from trainer.checkpoint import comparable

    return comparable(json.loads(json.dumps(cfg.as_dict())))


def read_record(run_dir: Path) -> dict | None:
    p = run_dir / RECORD
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:  # written atomically, so only a hand edit gets here
        raise SweepError(f"{p} is damaged; delete it and run the sweep again (the task is re-run)") from None


def check_finished_matches(task: Task) -> None:
    """A finished run in the task's directory must be of the task's config (else the spec changed under it)."""
    rec = read_record(task.run_dir)
    if rec is None:
        return
    old, new = rec.get("config", {}), comparable_config(task.cfg)
    if old != new:
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        shown = ", ".join(f"{k}: done {json.dumps(old.get(k))} vs spec {json.dumps(new.get(k))}" for k in diff[:3])
        raise SweepError(f"task {task.name} holds a finished run of another config ({shown}); "
                         "use another storage or delete that directory")
