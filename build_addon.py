"""Build the installable Blender extension zip: python build_addon.py [--out dist] [--wheels DIR]

Stages blender_addon/, the core package (diffgrasp_core/) and the bundled models (models/) into
build/extension/ (never edits committed files), then runs Blender's own extension builder: a
``blender`` binary if one is on PATH, else bl_pkg/cli/blender_ext.py from the installed bpy wheel.
``--wheels DIR`` bundles the platform wheels found there (torch etc., for offline studios) and
builds one zip per platform (``--split-platforms``). The zip is validated; its path is the last
line printed."""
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


IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "README.md", "*.tmp*")


def stage(build_dir: Path, wheels: Path | None = None) -> Path:
    src = build_dir / "extension"
    if src.exists():
        shutil.rmtree(src)
    shutil.copytree(ROOT / "blender_addon", src, ignore=IGNORE)
    shutil.copytree(ROOT / "diffgrasp_core", src / "diffgrasp_core", ignore=IGNORE)
    # the OMOMO baselines (models/baselines) are for the CLI's comparison only: not in the zip
    shutil.copytree(ROOT / "models", src / "models", ignore=shutil.ignore_patterns("__pycache__", "*.tmp*", "baselines"))
    if wheels is not None:
        found = sorted(Path(wheels).glob("*.whl"))
        if not found:
            raise SystemExit(f"error: no .whl files in {wheels}")
        (src / "wheels").mkdir()
        for w in found:
            shutil.copy2(w, src / "wheels" / w.name)
        man = (src / "blender_manifest.toml").read_text()
        listed = ", ".join(f'"./wheels/{w.name}"' for w in found)
        plats = sorted({p for w in found for p in wheel_platforms(w.name)})
        if not plats:
            raise SystemExit(f"error: no platform-specific wheel in {wheels} (names like *_x86_64.whl, *win_amd64.whl)")
        listed_p = ", ".join(f'"{p}"' for p in plats)
        man = man.replace("[permissions]", f"wheels = [{listed}]\nplatforms = [{listed_p}]\n\n[permissions]")
        (src / "blender_manifest.toml").write_text(man)
    return src


def wheel_platforms(name: str) -> set[str]:
    """Blender platform ids a wheel file (PEP 427 name) is for; empty for pure-Python wheels."""
    tag = name[:-4].split("-")[-1]
    out = set()
    for t in tag.split("."):
        if "manylinux" in t or t.startswith("linux"):
            out.add("linux-arm64" if "aarch64" in t else "linux-x64")
        elif t.startswith("win"):
            out.add("windows-arm64" if "arm64" in t else "windows-x64")
        elif t.startswith("macosx"):
            if "arm64" in t or "universal2" in t:
                out.add("macos-arm64")
            if "x86_64" in t or "universal2" in t:
                out.add("macos-x64")
    return out


def builder_command() -> list[str]:
    blender = shutil.which("blender")
    if blender:
        out = subprocess.run([blender, "--version"], capture_output=True, text=True)
        first = (out.stdout.split() + ["", "0"])[1]
        try:
            if tuple(int(x) for x in first.split(".")[:2]) >= (4, 2):
                return [blender, "--command", "extension"]
        except ValueError:
            pass
    return [sys.executable, str(find_blender_ext())]


def main(argv=None) -> Path:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=str(ROOT / "dist"))
    ap.add_argument("--build-dir", default=str(ROOT / "build"))
    ap.add_argument("--wheels", default=None, help="folder of platform wheels to bundle (one zip per platform)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = stage(Path(args.build_dir), Path(args.wheels) if args.wheels else None)
    cmd = builder_command()
    before = set(out.glob("diffgrasp-*.zip"))
    build = [*cmd, "build", "--source-dir", str(src), "--output-dir", str(out)]
    if args.wheels:
        build.append("--split-platforms")
    r = subprocess.run(build)
    if r.returncode != 0:
        raise SystemExit(f"error: Blender's extension builder failed (exit {r.returncode}); its message is above")
    zips = sorted(out.glob("diffgrasp-*.zip"), key=lambda p: p.stat().st_mtime)
    new = [z for z in zips if z not in before] or zips[-1:]
    for z in new:
        if subprocess.run([*cmd, "validate", str(z)]).returncode != 0:
            raise SystemExit(f"error: {z} did not validate")
    for z in new[:-1]:
        print(f"built {z}")
    print(f"built {new[-1]}")
    return new[-1]


if __name__ == "__main__":
    main()
