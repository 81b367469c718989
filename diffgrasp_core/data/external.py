"""Loaders for a user's own GRAB and ARCTIC copies: ``python -m diffgrasp_core prepare grab|arctic
--root DIR --out DIR --trust-dataset``, producing our dataset format (objects.json, meshes,
clips/*.npz at 15 Hz, split.json with the paper's protocol).

GRAB's ``.npz`` files hold pickled dicts and ARCTIC's ``.npy`` files are pickled dicts, so reading
them unpickles: only with ``--trust-dataset`` and only files under the root the user names.
The paper's protocol: subjects s1-s8 train (5% of their clips for validation), s9-s10 test;
apple, toothbrush, train, cubelarge, phone held out as unseen objects (not GRAB's own object split,
which holds out mug, wineglass, camera, binoculars, fryingpan and toothpaste).

The subjects' personal templates are fitted to 10 betas of the *neutral* model of the SMPL-X
folder given (``--body``), the body training uses (one body for every clip; the gender stays a
label of the clip): train with the same ``--body``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..rotations import axis_angle_to_matrix
from .clips import Clip, DataError, resample_clip, write_objects_json

PAPER_HELD_OUT = ("apple", "toothbrush", "train", "cubelarge", "phone")
TEST_SUBJECTS = (9, 10)  # GRAB names them s9, s10; ARCTIC s09, s10


def _subject_number(subject: str) -> int | None:
    try:
        return int(str(subject).lstrip("sS"))
    except ValueError:
        return None


def _under(root: Path, p: Path) -> Path:
    rp = p.resolve()
    if root.resolve() not in rp.parents and rp != root.resolve():
        raise DataError(f"{p} is outside the dataset root {root}: refusing to read it")
    return rp


def _load_pickled(root: Path, path: Path, trust: bool):
    if not trust:
        raise DataError(f"{path}: GRAB/ARCTIC files hold pickled Python objects; reading them runs code from "
                        "the file. Pass --trust-dataset if this is your own copy of the dataset")
    p = _under(root, path)
    if p.suffix == ".npz":
        with np.load(p, allow_pickle=True) as z:
            d = {k: z[k] for k in z.files}  # each z[k] decompresses (and unpickles) again: once
        return {k: (v.item() if v.dtype == object and v.shape == () else v) for k, v in d.items()}
    return np.load(p, allow_pickle=True).item()


def fit_betas(body_data, template: np.ndarray, num_betas: int = 10) -> np.ndarray:
    """Least-squares betas of a per-subject template mesh (same topology as the body model)."""
    if template.shape != body_data.v_template.shape:
        raise DataError(f"subject template has {template.shape[0]} vertices, the body model {body_data.num_vertices}: "
                        "GRAB/ARCTIC templates are in SMPL-X topology, so pass --body with the real SMPL-X files")
    A = body_data.shapedirs[:, :, :num_betas].reshape(-1, num_betas)
    b = (template - body_data.v_template).reshape(-1)
    return np.linalg.lstsq(A, b, rcond=None)[0].astype(np.float32)


def fit_residual_mm(body_data, template: np.ndarray, betas: np.ndarray) -> float:
    """RMS vertex distance (mm) between a template and its betas fit: personal templates carry detail
    10 betas cannot hold; a large value means the wrong body folder (or topology)."""
    fit = body_data.v_template + body_data.shapedirs[:, :, :len(betas)] @ betas
    return float(np.sqrt(((fit - template) ** 2).sum(-1).mean()) * 1000.0)


def _fit_subject(body_data, template: np.ndarray, who: str, progress) -> np.ndarray:
    b = fit_betas(body_data, template)
    r = fit_residual_mm(body_data, template, b)
    progress(f"{who}: template fitted to 10 betas of the neutral body, RMS residual {r:.1f} mm"
             + ("  (warning: large; is --body the SMPL-X folder the dataset was made with?)" if r > 5.0 else ""))
    return b


def _split(clips: list[Clip]) -> dict:
    split = {"train": [], "val": [], "test_objects": [], "test_subjects": []}
    for k, c in enumerate(clips):
        if c.object_id in PAPER_HELD_OUT:
            split["test_objects"].append(c.clip_id)
        elif _subject_number(c.subject) in TEST_SUBJECTS:
            split["test_subjects"].append(c.clip_id)
        elif k % 20 == 0:
            split["val"].append(c.clip_id)
        else:
            split["train"].append(c.clip_id)
    return split


def _read_mesh(p: Path, scale: float = 1.0):
    import trimesh

    m = trimesh.load(p, force="mesh", process=False)
    return np.asarray(m.vertices) * scale, np.asarray(m.faces)


def _write(out: Path, clips: list[Clip], meshes: dict, source: str) -> Path:
    import trimesh

    (out / "clips").mkdir(parents=True, exist_ok=True)
    (out / "objects").mkdir(exist_ok=True)
    reg = {}
    for oid, (v, f) in meshes.items():
        trimesh.Trimesh(v, f, process=False).export(out / "objects" / f"{oid}.ply")
        reg[oid] = {"file": f"objects/{oid}.ply", "source": source, "license": "see the dataset's licence"}
    write_objects_json(out, reg)
    for c in clips:
        c.save(out / "clips" / f"{c.clip_id}.npz")
    (out / "split.json").write_text(json.dumps(_split(clips)))
    return out


def _existing(p: Path, seq: Path) -> Path:
    if not p.is_file():
        raise DataError(f"{seq.name} names {p}, which does not exist: pass --root as the folder that holds "
                        "grab/ and tools/ (the GRAB download's layout)")
    return p


def prepare_grab(root: str | Path, out: str | Path, body_path=None, trust: bool = False, fps: float = 15.0,
                 progress=print) -> Path:
    """GRAB: ``grab/sXX/<object>_<intent>.npz`` (120 fps) -> our format at ``fps``. Uses
    ``body/params/fullpose`` (no MANO PCA), the object's ``params`` and ``object_mesh``, and the
    per-subject template ``body/vtemp`` (fitted to 10 betas)."""
    from ..body.model import find_model_file, read_model_file

    root = Path(root)
    if (root / "grab").is_dir():
        seqs, base = sorted((root / "grab").glob("s*/*.npz")), root
    else:  # --root pointing at the grab/ folder itself: its files' paths are relative to the folder above
        seqs, base = sorted(root.glob("s*/*.npz")), root.parent
    if not seqs:
        raise DataError(f"no GRAB sequences under {root} (expected grab/sXX/<object>_<intent>_<n>.npz)")
    clips, meshes, betas_cache = [], {}, {}
    neutral = read_model_file(find_model_file(body_path, "neutral"))
    for k, s in enumerate(seqs):
        d = _load_pickled(root, s, trust)
        subject = str(d.get("sbj_id", s.parent.name))
        gender = str(d.get("gender", "neutral"))
        obj = str(d.get("obj_name", s.stem.split("_")[0]))
        fr = float(d.get("framerate", 120.0))
        bp = d["body"]["params"]
        full = np.asarray(bp["fullpose"], np.float32).reshape(-1, 55, 3)
        T = full.shape[0]
        transl = np.asarray(bp["transl"], np.float32).reshape(T, 3)
        op = d["object"]["params"]
        # GRAB's ObjectModel places vertices as v @ R(global_orient) + transl (row vectors), i.e.
        # world = R^T v + t: our clips hold the rotation that maps object to world, R^T
        orot = axis_angle_to_matrix(torch.as_tensor(np.asarray(op["global_orient"], np.float32).reshape(T, 3))).numpy()
        orot = np.ascontiguousarray(orot.transpose(0, 2, 1))
        otr = np.asarray(op["transl"], np.float32).reshape(T, 3)
        if obj not in meshes:
            meshes[obj] = _read_mesh(_existing(base / str(d["object"]["object_mesh"]), s))
        key = subject
        if key not in betas_cache:
            tv, _ = _read_mesh(_existing(base / str(d["body"]["vtemp"]), s))
            betas_cache[key] = _fit_subject(neutral, tv, f"[grab] {subject}", progress)
        c = Clip(f"{subject}_{s.stem}", obj, subject, gender, betas_cache[key], fr, transl, full, orot, otr)
        clips.append(resample_clip(c, fps))
        progress(f"[grab] {k + 1}/{len(seqs)} {s.relative_to(root)}: {T} frames at {fr:g} fps")
    return _write(Path(out), clips, meshes, "GRAB (Taheri et al. 2020), user's copy")


def prepare_arctic(root: str | Path, out: str | Path, body_path=None, trust: bool = False, fps: float = 15.0,
                   max_articulation_deg: float = 5.0, progress=print) -> Path:
    """ARCTIC: ``raw_seqs/sXX/<object>_<action>.smplx.npy`` (SMPL-X params, 30 fps),
    ``<...>.object.npy`` (F x 7: articulation (rad), axis-angle (3), translation (3, mm)),
    ``meta/object_vtemplates/<object>/mesh.obj`` (mm) and ``meta/subject_vtemplates/sXX.obj``.
    Objects are rigid here: sequences whose articulation exceeds ``max_articulation_deg`` are
    skipped with a message."""
    from ..body.model import find_model_file, read_model_file

    root = Path(root)
    for cand in (root, root / "data", root / "arctic_data" / "data"):  # the folder holding raw_seqs/ and meta/
        if (cand / "raw_seqs").is_dir():
            root = cand
            break
    seqs = sorted(root.glob("raw_seqs/s*/*.smplx.npy"))
    if not seqs:
        raise DataError(f"no ARCTIC sequences under {root} (expected raw_seqs/sXX/<object>_<action>.smplx.npy)")
    misc = {}
    if (root / "meta" / "misc.json").is_file():
        misc = json.loads((root / "meta" / "misc.json").read_text())
    clips, meshes, betas_cache = [], {}, {}
    neutral = read_model_file(find_model_file(body_path, "neutral"))
    for k, s in enumerate(seqs):
        subject = s.parent.name
        name = s.name[: -len(".smplx.npy")]
        obj = name.split("_")[0]
        d = _load_pickled(root, s, trust)
        o = np.load(_under(root, s.with_name(name + ".object.npy")), allow_pickle=False)
        art = np.degrees(np.abs(o[:, 0])).max()
        if art > max_articulation_deg:
            progress(f"[arctic] skip {subject}/{name}: the object articulates by {art:.0f} degrees (rigid objects only)")
            continue
        T = o.shape[0]
        pose = np.concatenate([np.asarray(d[k2], np.float32).reshape(T, -1) for k2 in
                               ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose",
                                "left_hand_pose", "right_hand_pose")], 1)
        if pose.shape[1] != 165:
            raise DataError(f"{s}: SMPL-X pose has {pose.shape[1]} values per frame, expected 165 (full hand poses)")
        transl = np.asarray(d["transl"], np.float32).reshape(T, 3)
        gender = str(misc.get(subject, {}).get("gender", "neutral"))
        orot = axis_angle_to_matrix(torch.as_tensor(o[:, 1:4], dtype=torch.float32)).numpy()
        otr = (o[:, 4:7] / 1000.0).astype(np.float32)  # millimetres -> metres
        if obj not in meshes:
            meshes[obj] = _read_mesh(root / "meta" / "object_vtemplates" / obj / "mesh.obj", scale=1 / 1000.0)
        key = subject
        if key not in betas_cache:
            tv, _ = _read_mesh(root / "meta" / "subject_vtemplates" / f"{subject}.obj")
            betas_cache[key] = _fit_subject(neutral, tv, f"[arctic] {subject}", progress)
        c = Clip(f"{subject}_{name}", obj, subject, gender, betas_cache[key], 30.0, transl,
                 pose.reshape(T, 55, 3), orot, otr)
        clips.append(resample_clip(c, fps))
        progress(f"[arctic] {k + 1}/{len(seqs)} {subject}/{name}: {T} frames")
    if not clips:
        raise DataError(f"{root}: every ARCTIC sequence was skipped (articulated objects)")
    return _write(Path(out), clips, meshes, "ARCTIC (Fan et al. 2023), user's copy")
