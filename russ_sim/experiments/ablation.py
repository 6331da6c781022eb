"""Ablation arms of a sweep: `--set KEY=VALUE` (every episode), `--grid KEY=V1,V2,...`
(one arm per combination of the grid's values, every arm on the same seeds) and
`--arm KEY=VALUE` (one-at-a-time: a reference arm of the `--set` settings, and one arm per
`--arm` that differs from it in that one setting, e.g. an error budget).

Values go through the task settings layer (russ_sim.config): the text is read as YAML by
`parse_setting`, and each arm's settings build the TaskConfig of every kind of episode the
experiment runs, so a bad value, an unknown key or a combination the rules refuse fails
before any episode, with a ConfigError naming the key and what is valid."""

from __future__ import annotations

import itertools
import json
import typing
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import yaml

from russ_sim.config import FIELD_NAMES, ConfigError, TaskConfig, _typed, load_task, parse_setting
from russ_sim.experiments.paper import EXPERIMENTS, own_settings


def valid_keys(experiment: str) -> list[str]:
    """The keys --set/--grid take for `experiment`."""
    exp = EXPERIMENTS[experiment]
    if exp.task is None:
        return list(exp.own)
    return [k for k in FIELD_NAMES if k not in exp.fixed and k != "name"]


def _check_key(experiment: str, key: str) -> None:
    exp = EXPERIMENTS[experiment]
    if key in exp.fixed:
        raise ConfigError(f"{key} is set per episode by the {experiment} experiment (its episodes' own "
                          f"parameter); it cannot be set or gridded", key)
    if key not in valid_keys(experiment):
        keys = valid_keys(experiment)
        what = (f"valid: {', '.join(keys)}" if keys else "it takes none")
        kind = "TaskConfig fields" if exp.task is not None else "its own settings"
        raise ConfigError(f"{experiment} has no setting {key!r} ({kind}; {what})", key)


def _parse_item(experiment: str, key: str, text: str) -> Any:
    _check_key(experiment, key)
    if EXPERIMENTS[experiment].task is not None:
        return parse_setting(f"{key}={text}")[1]
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{key}: {text!r} is not a YAML value ({getattr(exc, 'problem', None) or exc})", key) from None
    return float(value) if isinstance(value, str) and _is_number(value) else value


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _split_key(item: str, option: str) -> tuple[str, str]:
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"{option} takes KEY=VALUE{'S' if option == '--grid' else ''}, got {item!r}")
    return key, text


def split_values(text: str) -> list[str]:
    """`V1,V2,...` split at the commas outside brackets and quotes (`[9, 14],[10, 15]` is two values)."""
    parts, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        cur += ch
    parts.append(cur)
    return [p.strip() for p in parts]


def parse_set(experiment: str, items: Iterable[str]) -> dict:
    """`--set KEY=VALUE` items → {key: value}; a key given twice is refused."""
    out: dict = {}
    for item in items or ():
        key, text = _split_key(item, "--set")
        if key in out:
            raise ConfigError(f"--set {key} given twice", key)
        out[key] = _parse_item(experiment, key, text)
    return out


def parse_grid(experiment: str, items: Iterable[str]) -> dict:
    """`--grid KEY=V1,V2,...` items → {key: [values]}."""
    out: dict = {}
    for item in items or ():
        key, text = _split_key(item, "--grid")
        if key in out:
            raise ConfigError(f"--grid {key} given twice: list all its values in one --grid {key}=V1,V2,...", key)
        texts = split_values(text)
        if any(t == "" for t in texts):
            raise ConfigError(f"--grid {key}={text!r}: an empty value (the values are V1,V2,... separated by commas)", key)
        out[key] = [_parse_item(experiment, key, t) for t in texts]
    return out


def parse_vary(experiment: str, items: Iterable[str]) -> list[dict]:
    """`--arm KEY=VALUE` items → [{key: value}], one per item, in order."""
    out: list[dict] = []
    for item in items or ():
        key, text = _split_key(item, "--arm")
        out.append({key: _parse_item(experiment, key, text)})
    return out


def _jsonable(v: Any) -> Any:
    return json.loads(json.dumps(v))


def _resolve(experiment: str, settings: Mapping, tiny: bool) -> dict:
    """`settings` checked as every episode kind of `experiment` would use them; returns them
    as the validated values (JSON types: a pair is a list)."""
    exp = EXPERIMENTS[experiment]
    for key in settings:
        _check_key(experiment, key)
    if exp.task is None:
        own = own_settings()
        out = {}
        for key, value in settings.items():
            tp, rule, _ = own[key]
            v = _typed(key, tp, _from_number(value, tp))
            if not rule.ok(v, TaskConfig()):
                raise ConfigError(f"{key}={value!r} is not valid: must be {rule.valid(TaskConfig())}", key)
            out[key] = v
        return _jsonable(out)
    seen = set()
    for spec in exp.episodes(1, tiny):  # one episode of each kind (case, arm of the experiment)
        params = json.dumps(spec["params"], sort_keys=True)
        if params in seen:
            continue
        seen.add(params)
        task, overrides, _ = exp.task({**spec, "settings": dict(settings)}, tiny)
        try:
            cfg = load_task(task, **overrides)
        except ConfigError as exc:
            where = f" (with the {experiment} experiment's settings {_show(overrides)})" if exc.field not in settings else ""
            raise ConfigError(f"{exc}{where}", exc.field) from None
    return _jsonable({k: getattr(cfg, k) for k in settings})


def _from_number(value: Any, tp: Any) -> Any:
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    tp = args[0] if len(args) == 1 else tp  # X | None: as X
    return float(value) if tp in (int, float) and isinstance(value, str) and _is_number(value) else value


def _show(values: Mapping) -> str:
    return ", ".join(f"{k}={label_value(v)}" for k, v in values.items())


def label_value(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v, separators=(",", ":"))


def arm_label(arm: Mapping) -> str:
    """The arm's name in keys and reports: `key=value` pairs joined by ','."""
    return ",".join(f"{k}={label_value(v)}" for k, v in arm.items())


def make_arms(experiment: str, settings: Mapping | None, grid: Mapping[str, Sequence] | None,
              tiny: bool, vary: Sequence[Mapping] | None = None) -> tuple[dict, dict, list[dict]]:
    """Validate --set and --grid (or --arm: `vary`) for `experiment`; returns (settings, grid,
    arms), values as validated (JSON types), arms in grid order: {"label", "arm" (the grid
    values), "settings" (--set and the arm's values)}. No grid: one arm with label ''. With
    `vary`, the first arm is the reference (label '', the --set settings alone) and each item
    of `vary` one more arm."""
    if experiment not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {experiment!r}; valid: {', '.join(EXPERIMENTS)}")
    settings = dict(settings or {})
    if vary:
        if grid:
            raise ConfigError("--grid and --arm make arms in two ways: give one of them", next(iter(grid)))
        return _one_at_a_time(experiment, settings, vary, tiny)
    grid = {k: list(v) if isinstance(v, (list, tuple)) else v for k, v in (grid or {}).items()}
    for key, values in grid.items():
        if not isinstance(values, list) or len(values) < 2:
            raise ConfigError(f"--grid {key}: needs two or more values (V1,V2,...), got {values!r}; "
                              f"one value for every episode is --set {key}=VALUE", key)
        if key in settings:
            raise ConfigError(f"{key} is in both --set and --grid: give it once", key)
    base = _resolve(experiment, settings, tiny)
    resolved_grid = {}
    for key, values in grid.items():
        vals = [_resolve(experiment, {**settings, key: v}, tiny)[key] for v in values]
        dup = [label_value(v) for k, v in enumerate(vals) if v in vals[:k]]
        if dup:
            raise ConfigError(f"--grid {key}: value {dup[0]} given twice", key)
        resolved_grid[key] = vals
    arms = []
    for combo in itertools.product(*resolved_grid.values()):  # no grid: one arm, {}
        arm = dict(zip(resolved_grid, combo))
        arms.append({"label": arm_label(arm), "arm": arm, "settings": _resolve(experiment, {**settings, **arm}, tiny)})
    return base, resolved_grid, arms


def _one_at_a_time(experiment: str, settings: dict, vary: Sequence[Mapping], tiny: bool) -> tuple[dict, dict, list[dict]]:
    base = _resolve(experiment, settings, tiny)
    arms = [{"label": "", "arm": {}, "settings": base}]
    for item in vary:
        if len(item) != 1:
            raise ConfigError(f"--arm takes one KEY=VALUE, got {dict(item)!r}")
        (key, value), = item.items()
        resolved = _resolve(experiment, {**settings, key: value}, tiny)
        v = resolved[key]
        reference = base[key] if key in base else _reference_value(experiment, settings, key, tiny)
        if reference is not _UNKNOWN and v == reference:
            raise ConfigError(f"--arm {key}={label_value(v)} is the reference arm's own value: an arm must differ from it", key)
        arm = {key: v}
        if any(a["arm"] == arm for a in arms):
            raise ConfigError(f"--arm {arm_label(arm)} given twice", key)
        arms.append({"label": arm_label(arm), "arm": arm, "settings": resolved})
    return base, {}, arms


_UNKNOWN = object()


def _reference_value(experiment: str, settings: dict, key: str, tiny: bool) -> Any:
    """`key`'s value in the reference arm when --set leaves it alone (_UNKNOWN for an
    experiment without a task, whose own settings' defaults are its own)."""
    exp = EXPERIMENTS[experiment]
    if exp.task is None:
        return _UNKNOWN
    spec = exp.episodes(1, tiny)[0]
    task, overrides, _ = exp.task({**spec, "settings": dict(settings)}, tiny)
    return _jsonable(getattr(load_task(task, **overrides), key))
