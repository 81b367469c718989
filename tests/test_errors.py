"""Bad body inputs give one clear line naming the file, what is wrong and what to do."""
import os
import subprocess
import sys

import numpy as np
import pytest

from diffgrasp_core.body.model import BodyModelError, find_model_file, load_body_model, read_model_file
from diffgrasp_core.cli import main

from .conftest import FREE_BODY, REPO


def test_missing_folder(tmp_path):
    with pytest.raises(BodyModelError, match="does not exist.*SMPLX_NEUTRAL.npz"):
        find_model_file(tmp_path / "nope")


def test_folder_without_file(tmp_path):
    with pytest.raises(BodyModelError, match=r"no SMPLX_MALE.npz in .*smplx/SMPLX_MALE.npz"):
        find_model_file(tmp_path, gender="male")


def test_free_body_has_no_gender_hint():
    with pytest.raises(BodyModelError, match="only the neutral body"):
        find_model_file(FREE_BODY.parents[1], gender="female")


def test_unknown_gender():
    with pytest.raises(BodyModelError, match="unknown gender 'robot'"):
        find_model_file(None, gender="robot")


def test_env_var_folder(tmp_path, monkeypatch):
    (tmp_path / "smplx").mkdir()
    (tmp_path / "smplx" / "SMPLX_NEUTRAL.npz").write_bytes(FREE_BODY.read_bytes())
    monkeypatch.setenv("DIFFGRASP_SMPLX_DIR", str(tmp_path))
    assert find_model_file() == tmp_path / "smplx" / "SMPLX_NEUTRAL.npz"
    monkeypatch.setenv("DIFFGRASP_SMPLX_DIR", str(tmp_path / "missing"))
    with pytest.raises(BodyModelError, match=r"\$DIFFGRASP_SMPLX_DIR"):
        find_model_file()


def test_corrupt_npz(tmp_path):
    bad = tmp_path / "SMPLX_NEUTRAL.npz"
    bad.write_bytes(FREE_BODY.read_bytes()[:5000])
    with pytest.raises(BodyModelError, match=f"{bad}.*not a readable .npz"):
        read_model_file(bad)
    bad.write_text("hello")
    with pytest.raises(BodyModelError, match="not a readable"):
        load_body_model(tmp_path)


def test_missing_keys_and_bad_shapes(tmp_path):
    arrays = dict(np.load(FREE_BODY))
    p = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(p, **{k: v for k, v in arrays.items() if k not in ("weights", "J_regressor")})
    with pytest.raises(BodyModelError, match="missing key.*J_regressor, weights"):
        read_model_file(p)
    np.savez(p, **{**arrays, "kintree_table": arrays["kintree_table"][:, :52]})
    with pytest.raises(BodyModelError, match="only SMPL-X models"):
        read_model_file(p)
    np.savez(p, **{**arrays, "weights": arrays["weights"][:-1]})
    with pytest.raises(BodyModelError, match="weights has shape"):
        read_model_file(p)


def test_pickle_files_are_refused(tmp_path):
    p = tmp_path / "SMPLX_NEUTRAL.pkl"
    p.write_bytes(b"\x80\x04N.")
    with pytest.raises(BodyModelError, match="not read.*npz"):
        read_model_file(p)


def test_object_arrays_are_never_unpickled(tmp_path):
    """Real SMPL-X npz files hold object arrays we do not need; reading must not touch them."""
    arrays = dict(np.load(FREE_BODY))
    arrays["part2num"] = np.array([{"a": 1}], dtype=object)
    p = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(p, **arrays)
    assert read_model_file(p).num_vertices == arrays["v_template"].shape[0]


def test_cli_prints_one_line(tmp_path, capsys):
    assert main(["body-picture", "--body", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: body model folder") and "\n" not in err


def test_core_does_not_import_bpy():
    code = ("import sys, diffgrasp_core, diffgrasp_core.body, diffgrasp_core.rotations, diffgrasp_core.cli, "
            "diffgrasp_core.body.free_body, diffgrasp_core.viz; assert 'bpy' not in sys.modules, 'bpy imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def _motion_file(tmp_path, **extra):
    import json

    p = tmp_path / "m.json"
    keys = [{"frame": 0, "location": [0.1, -0.45, 0.84], "rotation_quaternion": [1, 0, 0, 0]},
            {"frame": 30, "location": [0.1, -0.45, 1.1], "rotation_quaternion": [1, 0, 0, 0]}]
    p.write_text(json.dumps({"fps": 30, "keyframes": keys, **extra}))
    return p


@pytest.mark.parametrize("value", ["one", None, 1.5, True])
def test_motion_json_first_frame_must_be_a_frame_number(tmp_path, value):
    from diffgrasp_core.api import RequestError, read_motion_json

    with pytest.raises(RequestError, match="first_frame must be a whole frame number"):
        read_motion_json(_motion_file(tmp_path, first_frame=value))
    assert read_motion_json(_motion_file(tmp_path, first_frame=-12))["first_frame"] == -12


def _unwritable_out_base(tmp_path):
    mot = _motion_file(tmp_path)
    return ["generate", "--object", str(REPO / "examples" / "mug" / "mug.ply"), "--motion", str(mot),
            "--model", str(tmp_path / "no_model")]


def test_cli_refuses_an_unwritable_output_before_generating(tmp_path, capsys):
    """A folder named like the output, or a place no one can write a file (/proc): one line,
    exit 2, before any model is loaded (the model path does not even exist)."""
    base = _unwritable_out_base(tmp_path)
    (tmp_path / "x.npz").mkdir()
    assert main(base + ["--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out") and "is a folder" in err and "\n" not in err
    assert main(base + ["--out", "/proc/diffgrasp_test.npz"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --out") and "cannot be written" in err and "\n" not in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders: nothing to refuse")
def test_cli_refuses_an_output_in_a_read_only_folder(tmp_path, capsys):
    base = _unwritable_out_base(tmp_path)
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        assert main(base + ["--out", str(ro / "sub" / "y.npz")]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: --out") and "cannot be written" in err and "\n" not in err
    finally:
        os.chmod(ro, 0o755)


def test_saved_motion_is_readable_like_other_files(tmp_path):
    """GraspMotion.save writes through a temporary file (mkstemp: 0600); the result gets the usual
    permissions (0666 less the umask), so other accounts (a render farm) can read it."""
    import os

    from diffgrasp_core.api import GraspMotion
    from diffgrasp_core.files import _umask

    T = 3
    m = GraspMotion(trans=np.zeros((T, 3)), poses=np.zeros((T, 165)), betas=np.zeros(10), gender="neutral",
                    fps=30.0, contact=np.zeros((T, 2)), object_poses=np.tile(np.eye(4), (T, 1, 1)),
                    frames=np.arange(T), body_model="free", seed=0)
    p = m.save(tmp_path / "m.npz")
    assert os.stat(p).st_mode & 0o777 == 0o666 & ~_umask()
    umask = os.umask(0)
    os.umask(umask)
    assert _umask() == umask


def test_a_motion_file_with_an_infinite_first_frame_is_refused_in_one_line(tmp_path):
    """``first_frame: Infinity`` (Python's json reads it) is not a whole frame number (it raised
    OverflowError; found by the fuzz suite)."""
    import json

    from diffgrasp_core.api import RequestError, read_motion_json

    p = tmp_path / "m.json"
    p.write_text(json.dumps({"first_frame": float("inf"), "fps": 30, "keyframes": []}))
    with pytest.raises(RequestError, match="first_frame must be a whole frame number"):
        read_motion_json(p)
