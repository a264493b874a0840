"""One loader of the simulator settings, for deform-eval, the lerobot-eval env and the benchmarks.

The settings come from, in order: the checkpoints' deform_sim.json (the simulator their training
data came from; several checkpoints must agree), else the goal set's, else the defaults. Explicit
overrides (``--sim.*``, ``--grip.*``, ``--render.*``, or the env's fields) may only fill in what
the checkpoint does not fix: one that contradicts it is an error, and so is a goal set made with
other settings than the result. Fields that change nothing simulated (IGNORED_SIM_FIELDS) are free.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field, make_dataclass

from deform_dataset.config import EXPORT_PARTS as PARTS, GripConfig, RenderConfig, SimConfig, config_from_dict
from eval.goals import IGNORED_SIM_FIELDS, GoalSet, config_diff, plain_dict


@dataclass
class SimSettings:
    sim: SimConfig
    grip: GripConfig
    render: RenderConfig
    source: str  # where the base settings came from (a deform_sim.json path, "goal set" or "defaults")


def overrides_class(cls):
    """A dataclass with cls's fields, each defaulting to None (= not given): draccus parses the
    same dotted flags into it, and a given 0 stays 0 instead of looking unset."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            sub = overrides_class(hint)
            fields.append((f.name, sub, field(default_factory=sub)))
        else:
            fields.append((f.name, hint | None, field(default=None)))
    return make_dataclass(f"{cls.__name__}Overrides", fields)


SimOverrides, GripOverrides, RenderOverrides = (overrides_class(c) for c in PARTS.values())


def given(overrides) -> dict:
    """The fields of an overrides object that were set, as a nested dict."""
    out = {}
    for f in dataclasses.fields(overrides):
        value = getattr(overrides, f.name)
        if dataclasses.is_dataclass(value):
            value = given(value) or None
        if value is not None:
            out[f.name] = value
    return out


def _apply(cfg, values: dict, stored: dict | None, prefix: str, source: str, flag) -> None:
    for name, value in values.items():
        if not hasattr(cfg, name):
            raise ValueError(f"{flag(prefix + name)}: {type(cfg).__name__} has no field {name!r}")
        if isinstance(value, dict):
            _apply(getattr(cfg, name), value, (stored or {}).get(name), f"{prefix}{name}.", source, flag)
            continue
        value = tuple(value) if isinstance(value, list) else value
        if stored is not None and name in stored and name not in IGNORED_SIM_FIELDS:
            if plain_dict({"v": value})["v"] != stored[name]:
                raise ValueError(
                    f"{flag(prefix + name)}={value!r} contradicts the checkpoint's training simulator "
                    f"({source}: {prefix}{name}={stored[name]!r}); drop the flag to evaluate in that simulator")
        setattr(cfg, name, value)


def load_settings(checkpoint_metas: list[dict] = (), goal_set: GoalSet | None = None, goals_where: str = "",
                  overrides: dict | None = None, flag=lambda dotted: f"--{dotted}") -> SimSettings:
    """checkpoint_metas: policies.deform_wm.simulator_meta.read_simulator_meta() of each checkpoint;
    overrides: {"sim": {...}, "grip": {...}, "render": {...}} of explicitly given values only;
    flag: the command-line name of a dotted setting, for the error messages."""
    base, source = {}, "defaults"
    if checkpoint_metas:
        ref = checkpoint_metas[0]
        full = lambda meta, part: plain_dict(config_from_dict(PARTS[part], meta[part], meta["_path"]))  # noqa: E731
        for other in checkpoint_metas[1:]:
            for part in PARTS:
                probs = config_diff(part, full(ref, part), full(other, part), IGNORED_SIM_FIELDS)
                if probs:
                    raise ValueError(f"the checkpoints were trained in different simulators "
                                     f"({ref['_path']} vs {other['_path']}): " + "; ".join(probs))
        base, source = ref, ref["_path"]
    elif goal_set is not None:
        base, source = {"sim": goal_set.sim, "grip": goal_set.grip, "render": goal_set.render}, "goal set"
    cfgs = {}
    for part, cls in PARTS.items():
        cfgs[part] = config_from_dict(cls, base[part], f"{source}: {part}") if part in base else cls()
        stored = base.get(part) if checkpoint_metas else None
        _apply(cfgs[part], (overrides or {}).get(part, {}), stored, f"{part}.", source, flag)
    settings = SimSettings(cfgs["sim"], cfgs["grip"], cfgs["render"], source)
    settings.sim.validate()
    settings.grip.validate(settings.sim)
    settings.render.validate()
    if goal_set is not None:
        goal_set.check_compatible(settings.sim, settings.grip, settings.render, goals_where)
    return settings
