"""build_addon.py makes an extension zip that Blender (bpy from PyPI) installs and enables."""
import os
import subprocess
import sys
import textwrap

import pytest

from .conftest import REPO


def test_extension_builds_installs_and_enables(tmp_path):
    pytest.importorskip("bpy")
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
