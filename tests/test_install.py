"""A normal (non-editable) install works: the wheel carries the bundled body, model, example and
Blender scripts, and the demo run from another folder finds them."""
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

from .conftest import REPO


def test_wheel_installed_into_a_fresh_environment_runs_the_demo_from_another_folder(tmp_path):
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(REPO),
                        "-w", str(wheels)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    wheel, = wheels.glob("diffgrasp-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    share = "diffgrasp-0.1.0.data/data/share/diffgrasp/"
    for f in ("models/diffgrasp_small/model.safetensors", "models/body/smplx/SMPLX_NEUTRAL.npz",
              "models/baselines/body/config.json", "examples/mug/MOTION.json", "blender_addon/import_npz.py"):
        assert share + f in names, f

    # a fresh environment: its own prefix and site-packages (the wheel goes there), the test
    # environment's packages (torch, numpy, bpy ...) after them; none of the checkout
    env_dir = tmp_path / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], check=True)
    py = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    # --ignore-installed: pip would otherwise uninstall the test environment's own (editable) copy first
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-compile", "--ignore-installed", "-q",
                        "--prefix", str(env_dir), str(wheel)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    own = subprocess.run([sys.executable, "-c", "import diffgrasp_core; print(diffgrasp_core.__file__)"],
                         capture_output=True, text=True, cwd=tmp_path)
    assert own.returncode == 0 and Path(own.stdout.strip()).is_relative_to(REPO), own  # the test's own copy kept
    assert (env_dir / "share" / "diffgrasp" / "models" / "diffgrasp_small" / "config.json").is_file()

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "DIFFGRASP_SHARE")}
    where = subprocess.run([str(py), "-c", "import diffgrasp_core, diffgrasp_core.api as a; "
                            "print(diffgrasp_core.__file__); print(a.DEFAULT_MODEL)"],
                           capture_output=True, text=True, cwd=elsewhere, env=env)
    assert where.returncode == 0, where.stderr
    module, model = where.stdout.split()
    assert Path(module).is_relative_to(env_dir) and Path(model).is_relative_to(env_dir / "share"), where.stdout
    r = subprocess.run([str(py), "-m", "diffgrasp_core", "demo", "--out-dir", "demo_out"], capture_output=True,
                       text=True, cwd=elsewhere, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = elsewhere / "demo_out"
    assert (out / "demo.npz").stat().st_size > 10_000 and (out / "demo.gif").is_file()
    assert (out / "demo.blend").is_file(), r.stdout[-2000:]  # the Blender scripts came with the wheel
    assert "hold_ratio" in r.stdout
