"""Build the installable Blender extension zip: python build_addon.py [--out dist]

Stages blender_addon/ into build/extension/ (never edits committed files) and runs Blender's own
extension builder (bl_pkg/cli/blender_ext.py, shipped with the bpy wheel; no blender binary
needed). The core and the bundled models join the zip with the add-on issue."""
from __future__ import annotations

import argparse
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent


def find_blender_ext() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("error: bpy is not installed (pip install -e '.[dev]'); it ships Blender's extension builder")
    base = Path(list(spec.submodule_search_locations)[0])
    hits = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not hits:
        raise SystemExit(f"error: no bl_pkg/cli/blender_ext.py under {base}")
    return hits[-1]


def stage(build_dir: Path) -> Path:
    src = build_dir / "extension"
    if src.exists():
        shutil.rmtree(src)
    shutil.copytree(ROOT / "blender_addon", src, ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "README.md"))
    return src


def main(argv=None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "dist"))
    ap.add_argument("--build-dir", default=str(ROOT / "build"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = stage(Path(args.build_dir))
    subprocess.run([sys.executable, str(find_blender_ext()), "build", "--source-dir", str(src),
                    "--output-dir", str(out)], check=True)
    zips = sorted(out.glob("diffgrasp-*.zip"), key=lambda p: p.stat().st_mtime)
    print(f"built {zips[-1]}")
    return zips[-1]


if __name__ == "__main__":
    main()
