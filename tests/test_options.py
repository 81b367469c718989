"""The generation settings are defined once (diffgrasp_core/options.py) and reach the request,
the CLI, batch.py and the add-on's properties from there."""
import argparse
import dataclasses
import importlib.util
import sys

import pytest

from diffgrasp_core import options
from diffgrasp_core.api import GraspRequest, RequestError, check_fields, sampler_config
from diffgrasp_core.cli import _request_from_args, build_parser

from .conftest import REPO

DUMMY = options.Setting("dummy_knob", int, 3, "Dummy knob", "a setting added by a test", low=0, high=9,
                        config="overlap", addon="dummy_knob")


def _batch_module():
    spec = importlib.util.spec_from_file_location("_batch_for_test", REPO / "blender_addon" / "batch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_setting_is_a_request_field_with_its_default_and_a_cli_flag(tmp_path):
    fields = {f.name: f for f in dataclasses.fields(GraspRequest)}
    motion = tmp_path / "m.json"
    motion.write_text('{"fps": 30, "keyframes": []}')
    args = build_parser().parse_args(["generate", "--object", "o.obj", "--motion", str(motion), "--out", "o.npz"])
    req = _request_from_args(args)
    flags = {a for act in build_parser()._subparsers._group_actions[0].choices["generate"]._actions
             for a in act.option_strings}
    for s in options.SETTINGS:
        assert fields[s.name].default == s.default and fields[s.name].kw_only, s.name
        assert getattr(req, s.name) == s.default, s.name  # the CLI's defaults are the request's
        assert s.cli_flag in flags, s.name
    off = build_parser().parse_args(["generate", "--object", "o.obj", "--motion", str(motion), "--out", "o.npz",
                                     "--no-lock", "--no-look", "--seed", "7", "--hand", "Left", "--max-duration", "60"])
    r = _request_from_args(off)
    assert (r.lock, r.look, r.seed, r.hand, r.max_duration, r.plant) == (False, False, 7, "left", 60.0, None)
    cfg = sampler_config(r)
    assert cfg.lock is False and cfg.look is False and cfg.plant is True  # None: the sampler's own


def test_settings_that_tune_the_sampler_reach_its_config():
    cfg = sampler_config(GraspRequest(fps=30.0, keyframes=[], guide_gs=False, close=False))
    assert cfg.guide.use_gs is False and cfg.guide.use_ho is True and cfg.lock_close is False
    assert sampler_config(GraspRequest(fps=30.0, keyframes=[], sampler="paper")).lock is False  # the paper's own
    with pytest.raises(RequestError, match="close must be True or False"):
        check_fields(GraspRequest(fps=30.0, keyframes=[], close="yes"))


def test_batch_takes_the_addon_settings_by_their_addon_names():
    batch = _batch_module()
    a = batch.parse(["--object", "Mug", "--out", "x.blend"])
    props = options.addon_properties()
    for name, kind, kw in props:
        assert getattr(a, name) == kw["default"], name
    b = batch.parse(["--object", "Mug", "--out", "x.blend", "--candidates", "4", "--quality", "paper", "--no-lock",
                     "--max-minutes", "40", "--hand", "left"])
    got = options.from_addon({n: getattr(b, n) for n, _, _ in props})
    assert got["samples"] == 4 and got["sampler"] == "paper" and got["lock"] is False and got["hand"] == "left"
    assert got["max_duration"] == 2400.0  # the add-on counts minutes, the request seconds


def test_a_new_setting_is_seen_by_the_request_the_cli_batch_and_the_addon():
    settings = options.SETTINGS + (DUMMY,)
    cls = options.settings_class(settings)
    assert cls().dummy_knob == 3
    with pytest.raises(options.SettingError, match="dummy_knob must be an integer in 0..9"):
        options.check(cls(dummy_knob=12), settings)
    ap = argparse.ArgumentParser()
    options.add_flags(ap, settings)
    got = options.from_flags(ap.parse_args(["--dummy-knob", "5"]), settings)
    assert got["dummy_knob"] == 5 and options.config_overrides(cls(**got), settings)["overlap"] == 5
    spec = {name: (kind, kw) for name, kind, kw in options.addon_properties(settings)}
    assert spec["dummy_knob"] == ("IntProperty", {"name": "Dummy knob", "default": 3, "description": "A setting added "
                                                  "by a test", "min": 0, "max": 9})
    bp = argparse.ArgumentParser()
    options.add_batch_flags(bp, settings)
    assert options.from_addon(vars(bp.parse_args(["--dummy-knob", "6"])), settings)["dummy_knob"] == 6


def test_the_options_module_stays_pure_python():
    """The add-on reads it before the core's dependencies are installed."""
    code = ("import sys; sys.path.insert(0, %r); import diffgrasp_core.options; "
            "assert not {'torch', 'numpy', 'scipy'} & set(sys.modules), sorted(sys.modules)") % str(REPO)
    import subprocess

    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_the_docs_list_every_setting():
    api_doc = (REPO / "docs" / "API.md").read_text()
    cli_doc = (REPO / "docs" / "CLI.md").read_text()
    for s in options.SETTINGS:
        assert f"`{s.name}`" in api_doc, s.name
        assert f"`{s.cli_flag}" in cli_doc, s.cli_flag
