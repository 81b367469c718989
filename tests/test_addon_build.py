"""build_addon.py makes an extension zip that Blender (bpy from PyPI) installs and enables."""
import os
import subprocess
import sys
import textwrap

import pytest

from .conftest import REPO, need


def test_extension_builds_installs_and_enables(tmp_path):
    need("bpy")
    sys.path.insert(0, str(REPO))
    import build_addon

    zip_path = build_addon.main(["--out", str(tmp_path / "dist"), "--build-dir", str(tmp_path / "build")])
    assert zip_path.is_file()
    script = textwrap.dedent(f"""
        import bpy, addon_utils
        bpy.ops.extensions.package_install_files(filepath={str(zip_path)!r}, repo="user_default", enable_on_install=True)
        mod = "bl_ext.user_default.diffgrasp"
        assert mod in bpy.context.preferences.addons, list(bpy.context.preferences.addons.keys())
        prefs = bpy.context.preferences.addons[mod].preferences
        assert prefs.smplx_dir == ""
        addon_utils.disable(mod, default_set=True)
        assert mod not in bpy.context.preferences.addons
        print("OK")
    """)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender_user"),
               XDG_CACHE_HOME=str(tmp_path / "cache"), TMPDIR=str(tmp_path))
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]


def test_offline_build_bundles_wheels_per_platform(tmp_path):
    """--wheels DIR: the wheels go into the zip under ./wheels, one zip per platform."""
    need("bpy")
    import zipfile

    sys.path.insert(0, str(REPO))
    import build_addon

    wh = tmp_path / "wheels"
    wh.mkdir()
    for n in ("fakepkg-1.0-cp311-cp311-manylinux_2_28_x86_64.whl", "fakepkg-1.0-cp311-cp311-win_amd64.whl"):
        with zipfile.ZipFile(wh / n, "w") as z:
            z.writestr("fakepkg/__init__.py", "")
    build_addon.main(["--out", str(tmp_path / "dist"), "--build-dir", str(tmp_path / "build"), "--wheels", str(wh)])
    zips = sorted((tmp_path / "dist").glob("diffgrasp-*.zip"))
    assert [z.name.split("-")[-1] for z in zips] == ["linux_x64.zip", "windows_x64.zip"]
    for z, tag in zip(zips, ("manylinux", "win_amd64")):
        names = zipfile.ZipFile(z).namelist()
        wheels = [n for n in names if n.endswith(".whl")]
        assert len(wheels) == 1 and tag in wheels[0]
        assert any(n.endswith("diffgrasp_core/api.py") for n in names)
        assert any(n.endswith("models/body/smplx/SMPLX_NEUTRAL.npz") for n in names)
        assert not any("models/baselines" in n for n in names)  # the OMOMO stages stay outside
    assert build_addon.wheel_platforms("x-1-py3-none-any.whl") == set()
