"""The generation settings, each defined once.

Every setting below is, with the same default, range and description:
- a field of ``api.GraspRequest`` (``GenerationSettings`` is its base class), type-checked by
  ``check``;
- a flag of ``python -m diffgrasp_core generate`` (``add_flags`` / ``from_flags``);
- where it has an ``addon`` name, a property of the Blender add-on's panel and of its Generate
  Grasp operator and an argument of ``blender_addon/batch.py`` (``addon_properties`` gives the
  property specifications, ``from_addon`` reads the add-on's values back).

A setting that tunes the sampler names its ``SamplerConfig`` field (``config``; "guide.use_gs" is
a field of its guidance); None there leaves the sampler's own value (the paper's sampler has no
grasp lock). Pure Python: the add-on imports this module before the core's dependencies are
installed.
"""
from __future__ import annotations

import argparse
import dataclasses
import numbers
from dataclasses import dataclass, field

MAX_SEED = 2**63 - 1 - 64  # the candidates' seeds (seed + i, i < 64) fit a signed 64-bit integer


@dataclass(frozen=True)
class Choice:
    value: str
    label: str
    help: str


@dataclass(frozen=True)
class Setting:
    name: str  # the request's field
    kind: type  # bool, int, float or str
    default: object  # None: the sampler's own value (``config``) or no limit
    label: str
    help: str
    choices: tuple = ()  # (Choice, ...) for a str setting
    low: float | None = None
    high: float | None = None
    optional: bool = False  # None is a value (the default "unset")
    flag: str | None = None  # the CLI flag; None: "--" + the name (a bool that defaults on: "--no-" + it)
    config: str | None = None  # the SamplerConfig field it sets ("guide.x": a field of its GuidanceConfig)
    addon: str | None = None  # its name in the add-on and in batch.py (None: not there)
    addon_default: object = None  # the add-on's default where the request's is None
    metavar: str | None = None  # the CLI's name for its value
    addon_unit: float = 1.0  # request units per add-on unit (60: the add-on counts minutes)
    addon_label: str | None = None  # the add-on's label, where it differs (its unit)
    addon_low: float | None = None  # the add-on's lower end, where it differs
    addon_high: float | None = None  # the add-on's upper end, where it differs

    @property
    def cli_flag(self) -> str:
        if self.flag:
            return self.flag
        on = self.kind is bool and self.default is not False
        return ("--no-" if on else "--") + self.name.replace("_", "-")


SETTINGS: tuple[Setting, ...] = (
    Setting("seed", int, 0, "Seed",
            "the random start of the generation: the same seed and settings give the same motion",
            low=0, high=MAX_SEED, addon="seed"),
    Setting("samples", int, 1, "Candidates",
            "candidates generated and ranked by plausibility, the best kept (4: fewer dropped grasps, less "
            "penetration and sliding, about 3x the time)", low=1, high=64, addon="candidates", addon_high=16),
    Setting("sampler", str, "fast", "Quality", "how long the generator works on the motion",
            choices=(Choice("fast", "Fast (50 steps)", "50 denoising steps, then the corrections and the hand lock "
                                                         "(the default)"),
                     Choice("paper", "Paper (1000 steps)", "the authors' original sampler: about 8 times slower, no "
                                                           "hand lock; to compare with the paper")),
            addon="quality"),
    Setting("steps", int, None, "Steps", "diffusion steps (default: the sampler's)", low=1, high=1000, optional=True),
    Setting("guidance", bool, True, "Guidance",
            "reconstruction guidance during sampling (off: plain sampling, and no grasp lock)"),
    Setting("guide_gs", bool, None, "Steady grip",
            "while a hand holds the object, keep the hand in the same place on it as the object moves, so the grip "
            "does not drift or slide (bends the arms and upper body)",
            optional=True, config="guide.use_gs", addon="guide_gs", addon_default=True),
    Setting("guide_ho", bool, None, "Hands on the surface",
            "bring the holding hand's fingers and palm onto the object's surface, and push them out where they sink "
            "into it", optional=True, config="guide.use_ho", addon="guide_ho", addon_default=True),
    Setting("guide_feet", bool, None, "Feet on the floor",
            "keep the character on the floor (z = 0): raises the body where a foot or any part sinks below it",
            optional=True, config="guide.use_feet", addon="guide_feet", addon_default=True),
    Setting("lock", bool, None, "Lock hands to the object",
            "held hands move rigidly with the object (no sliding; the torso leans where the arm alone cannot "
            "reach); only with the fast sampler and some guidance on",
            optional=True, flag="--no-lock", config="lock", addon="lock_grasp", addon_default=True),
    Setting("close", bool, None, "Close the fingers",
            "a held hand that does not hold the object (by opposing contacts or a palm under it) is closed on it "
            "first (off: the network's fingers)", optional=True, flag="--no-close", config="lock_close"),
    Setting("look", bool, None, "Look at the object",
            "the neck and head turn toward the object while a hand reaches for it or handles it",
            optional=True, flag="--no-look", config="look"),
    Setting("plant", bool, None, "Plant the feet", "a standing foot is held where it stands",
            optional=True, flag="--no-plant", config="plant"),
    Setting("hand", str, "auto", "Hand",
            "the hand to grasp with: the body stands with the object on that side and candidates holding with it "
            "rank first",
            choices=(Choice("auto", "Auto", "the model chooses, from where the object moves"),
                     Choice("left", "Left", "grasp with the left hand: the body stands with the object on its left"),
                     Choice("right", "Right", "grasp with the right hand: the body stands with the object on its "
                                              "right")),
            addon="hand"),
    Setting("max_duration", float, None, "Longest motion",
            "the longest motion generated, in seconds (the add-on: minutes); a longer one is refused with an estimate "
            "of the time it would take (about a minute of computing per minute of motion on a 2-core CPU; default "
            "15 minutes)", low=0.0, optional=True, flag="--max-duration", metavar="SECONDS", addon="max_minutes",
            addon_default=15.0, addon_unit=60.0, addon_label="Longest motion (min)", addon_low=0.5, addon_high=600.0),
)
BY_NAME = {s.name: s for s in SETTINGS}


def settings_class(settings=SETTINGS, name: str = "GenerationSettings"):
    """A dataclass with one keyword-only field per setting (its default): ``api.GraspRequest``'s base."""
    return dataclasses.make_dataclass(
        name, [(s.name, s.kind if not s.optional else (s.kind | None), field(default=s.default, metadata={"setting": s}))
               for s in settings], kw_only=True)


GenerationSettings = settings_class()
GenerationSettings.__doc__ = "The generation settings of a request (``options.SETTINGS``), keyword-only."
GenerationSettings.__module__ = __name__  # found again by pickle and copy


class SettingError(ValueError):
    """A setting of the wrong type or out of its range; the message names it."""


def check_value(s: Setting, v) -> None:
    """Raise SettingError unless ``v`` is a value of setting ``s`` (its type, range, choices)."""
    def bad(must):
        raise SettingError(f"{s.name} must be {must}, got {type(v).__name__} {v!r:.60}")

    if v is None:
        if not s.optional:
            bad(f"{_kind_words(s)}")
        return
    if s.kind is bool:
        if not _is_bool(v):
            bad("True or False")
    elif s.kind is int:
        if _is_bool(v) or not isinstance(v, numbers.Integral) or not _in(s, v):
            bad(_kind_words(s))
    elif s.kind is float:  # a float setting with low 0 must be above it (a duration)
        if _is_bool(v) or not isinstance(v, numbers.Real) or not _in(s, v) or (s.low == 0.0 and not v > 0):
            bad(_kind_words(s))
    elif s.kind is str:
        if not isinstance(v, str):
            bad("a string")
        if s.choices and v.lower() not in [c.value for c in s.choices]:
            raise SettingError(f"unknown {s.name} {v!r}: use one of {', '.join(c.value for c in s.choices)}")


def _is_bool(v) -> bool:
    return isinstance(v, bool) or getattr(getattr(v, "dtype", None), "kind", "") == "b"


def _in(s: Setting, v) -> bool:
    return (s.low is None or v >= s.low) and (s.high is None or v <= s.high) and v == v


def _kind_words(s: Setting) -> str:
    rng = ""
    if s.kind is int:
        rng = f"an integer in {int(s.low) if s.low is not None else '..'}..{int(s.high) if s.high is not None else ''}"
    elif s.kind is float:
        rng = "a positive number" if s.low == 0.0 else "a number"
    elif s.kind is bool:
        rng = "True or False"
    else:
        rng = "a string"
    return rng + (" (or None)" if s.optional else "")


def check(obj, settings=SETTINGS) -> None:
    """Every setting of ``obj`` (a request) of its type and within its range (SettingError)."""
    for s in settings:
        check_value(s, getattr(obj, s.name))


def config_overrides(obj, settings=SETTINGS) -> dict:
    """{SamplerConfig field ("guide.x" for its guidance's): value} of the settings ``obj`` sets."""
    return {s.config: getattr(obj, s.name) for s in settings if s.config and getattr(obj, s.name) is not None}


# --- the CLI ---
def add_flags(parser: argparse.ArgumentParser, settings=SETTINGS) -> None:
    """One flag per setting: a value flag, or for a bool a switch that turns it off (on where it
    defaults off)."""
    for s in settings:
        dest = s.name
        if s.kind is bool:
            on = s.default is not False
            parser.add_argument(s.cli_flag, dest=dest, action="store_const", const=not on, default=s.default,
                                help=_switch_help(s, on))
        elif s.choices:
            parser.add_argument(s.cli_flag, dest=dest, type=str.lower, choices=[c.value for c in s.choices],
                                default=s.default, help=f"{s.help} (default {s.default})")
        else:
            parser.add_argument(s.cli_flag, dest=dest, type=s.kind, default=s.default,
                                metavar=s.metavar,
                                help=s.help + ("" if s.default is None else f" (default {s.default})"))


def _switch_help(s: Setting, on: bool) -> str:
    return f"{'turn off' if on else 'turn on'} {s.label.lower()}: {s.help}"


def from_flags(args: argparse.Namespace, settings=SETTINGS) -> dict:
    """{name: value} of the settings parsed by ``add_flags``."""
    return {s.name: getattr(args, s.name) for s in settings if hasattr(args, s.name)}


# --- the add-on and batch.py ---
def addon_properties(settings=SETTINGS) -> list[tuple[str, str, dict]]:
    """(property name, bpy property kind, its keyword arguments) per add-on setting: kind one of
    BoolProperty, IntProperty, FloatProperty, EnumProperty (items: upper-case identifiers)."""
    out = []
    for s in settings:
        if not s.addon:
            continue
        default = s.addon_default if s.default is None else s.default
        desc = s.help[:1].upper() + s.help[1:]
        if s.kind is bool:
            out.append((s.addon, "BoolProperty", {"name": s.label, "default": bool(default), "description": desc}))
        elif s.choices:
            items = [(c.value.upper(), c.label, c.help[:1].upper() + c.help[1:]) for c in s.choices]
            out.append((s.addon, "EnumProperty", {"name": s.label, "items": items, "default": str(default).upper(),
                                                  "description": desc}))
        elif s.kind is int:
            kw = {"name": s.label, "default": int(default), "description": desc}
            if s.low is not None:
                kw["min"] = int(s.low)
            hi = s.addon_high if s.addon_high is not None else s.high
            if hi is not None:
                kw["max"] = int(min(hi, 2**31 - 1))
            out.append((s.addon, "IntProperty", kw))
        else:
            kw = {"name": s.addon_label or s.label, "default": float(default), "description": desc, "precision": 1}
            lo = s.addon_low if s.addon_low is not None else s.low
            if lo is not None:
                kw["min"] = float(lo)
            if s.addon_high is not None:
                kw["max"] = float(s.addon_high)
            out.append((s.addon, "FloatProperty", kw))
    return out


def from_addon(values: dict, settings=SETTINGS) -> dict:
    """{request field: value} from the add-on's (or batch.py's) values by add-on name: enum
    identifiers in lower case, add-on units converted."""
    out = {}
    for s in settings:
        if not s.addon or s.addon not in values:
            continue
        v = values[s.addon]
        if s.choices:
            v = str(v).lower()
        elif s.kind is bool:
            v = bool(v)
        elif s.kind is int:
            v = int(v)
        elif v is not None:
            v = float(v) * s.addon_unit
        out[s.name] = v
    return out


def add_batch_flags(parser: argparse.ArgumentParser, settings=SETTINGS) -> None:
    """batch.py's flags of the add-on settings, by add-on name, in the add-on's units."""
    for name, kind, kw in addon_properties(settings):
        flag = "--" + name.replace("_", "-")
        if kind == "BoolProperty":
            on = kw["default"]
            s = next(x for x in settings if x.addon == name)
            parser.add_argument(s.cli_flag, dest=name, action="store_const", const=not on, default=on,
                                help=_switch_help(s, on))
        elif kind == "EnumProperty":
            parser.add_argument(flag, dest=name, type=str.upper, choices=[i[0] for i in kw["items"]],
                                default=kw["default"], help=kw["description"])
        else:
            parser.add_argument(flag, dest=name, type=int if kind == "IntProperty" else float, default=kw["default"],
                                help=kw["description"] + f" (default {kw['default']})")
