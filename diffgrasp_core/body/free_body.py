"""Build the free SMPL-X-format body from the `anny` package's CC0 MakeHuman mesh.

Run ``python -m diffgrasp_core build-body`` (needs the dev extra: ``anny``). Steps (models/body/README.md):
1. sample adult phenotypes with anny's calibrated shape distribution and take each rest mesh
   (A-pose, z-up, facing -y) with its bone heads/tails and skin weights;
2. map anny's MakeHuman bones onto SMPL-X's 55 joints; every other bone's skin weight goes to its
   nearest mapped ancestor (toes -> foot, metacarpals -> wrist, face -> head/jaw...);
3. rotate to SMPL-X's canonical frame (y-up, facing +z) and re-pose each sample from its A-pose
   to a T-pose (arms along +-x, elbows straight, palms down, fingers straight and level, thumbs
   at 45 degrees), baked with linear blend skinning, so that zero pose = rest as in SMPL-X;
4. PCA over the T-posed samples -> template and 10 shape directions scaled to unit variance
   (beta ~ N(0, 1) covers the sampled population);
5. fit a sparse, non-negative, sum-to-one J_regressor per joint on the vertices around it;
6. reorder the vertices so smplx's hard-coded extra-joint ids (nose, eyes, ears, fingertips,
   toes, heels) land on those features; zero posedirs, identity hand PCA, placeholder landmarks.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import smplx_format as fmt

BUILDER_VERSION = 1

_SIDE = {"L": "left", "R": "right"}
_FINGER_OF = {"index": 2, "middle": 3, "pinky": 5, "ring": 4, "thumb": 1}  # SMPL-X -> MakeHuman finger


def joint_bone_map() -> dict[str, str]:
    """SMPL-X joint name -> the MakeHuman bone whose head is that joint ('' = computed)."""
    m = {"pelvis": "spine05", "spine1": "spine04", "spine2": "spine02", "spine3": "spine01",
         "neck": "neck01", "head": "head", "jaw": "jaw"}
    for s, side in _SIDE.items():
        m.update({
            f"{side}_hip": f"upperleg01.{s}", f"{side}_knee": f"lowerleg01.{s}",
            f"{side}_ankle": f"foot.{s}", f"{side}_foot": "",  # mean of the toe bases
            f"{side}_collar": f"clavicle.{s}", f"{side}_shoulder": f"upperarm01.{s}",
            f"{side}_elbow": f"lowerarm01.{s}", f"{side}_wrist": f"wrist.{s}",
            f"{side}_eye_smplhf": f"eye.{s}",
        })
        for finger, k in _FINGER_OF.items():
            for seg in (1, 2, 3):
                m[f"{side}_{finger}{seg}"] = f"finger{k}-{seg}.{s}"
    assert set(m) == set(fmt.JOINT_NAMES)
    return m


def bone_to_joint(bone_labels: list[str], bone_parents: list[int]) -> np.ndarray:
    """(n_bones,) SMPL-X joint index that takes each bone's skin weight."""
    jm = joint_bone_map()
    direct = {b: fmt.JOINT_INDEX[j] for j, b in jm.items() if b}
    out = np.full(len(bone_labels), -1)
    for i, b in enumerate(bone_labels):
        if b.startswith("toe"):
            out[i] = fmt.JOINT_INDEX[f"{_SIDE[b[-1]]}_foot"]
            continue
        k = i
        while k >= 0 and bone_labels[k] not in direct:
            k = bone_parents[k]
        out[i] = direct[bone_labels[k]] if k >= 0 else fmt.JOINT_INDEX["pelvis"]  # root
    return out


# --- small rotation helpers (numpy, float64) ---
def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Minimal rotation taking direction a to direction b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -0.999999:  # opposite: any perpendicular axis
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _frame(a: np.ndarray, n: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a)
    n = n - (n @ a) * a
    n /= np.linalg.norm(n)
    return np.stack([a, n, np.cross(a, n)], 1)




TO_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # anny (z-up, -y front) -> y-up, +z front


@dataclass
class _Sample:
    verts: np.ndarray  # (V, 3) y-up
    joints: np.ndarray  # (55, 3)
    tips: dict  # joint index of a distal segment -> (3,) its tail (fingertip)


def _tpose_rotations(s: _Sample) -> np.ndarray:
    """Global (rest-relative) rotations (55, 3, 3) that take this A-posed sample to the T-pose."""
    J = s.joints
    G = np.tile(np.eye(3), (fmt.NUM_JOINTS, 1, 1))
    I = fmt.JOINT_INDEX
    for side, sx in (("left", 1.0), ("right", -1.0)):
        out = np.array([sx, 0.0, 0.0])
        sh, el, wr = I[f"{side}_shoulder"], I[f"{side}_elbow"], I[f"{side}_wrist"]
        # collars stay; upper arm and forearm along +-x, the forearm inheriting the arm's twist
        G[sh] = _rot_between(J[el] - J[sh], out)
        G[el] = _rot_between(G[sh] @ (J[wr] - J[el]), out) @ G[sh]
        # hand: wrist -> middle base along +-x, palm normal down
        a = J[I[f"{side}_middle1"]] - J[wr]
        across = J[I[f"{side}_index1"]] - J[I[f"{side}_pinky1"]]
        n = sx * np.cross(a, across)
        G[wr] = _frame(out, np.array([0, -1.0, 0])) @ _frame(a, n).T
        for finger in fmt.FINGERS:
            ids = [I[f"{side}_{finger}{k}"] for k in (1, 2, 3)]
            ends = [J[ids[1]], J[ids[2]], s.tips[ids[2]]]
            if finger == "thumb":
                # along the palm's front edge at 45 degrees, slightly below the palm plane
                target = np.array([sx, -0.2, 1.0])
            else:
                d = G[wr] @ (ends[0] - J[ids[0]])
                target = np.array([d[0], 0.0, d[2]])  # straight and level, keeping the splay
            parent = G[wr]
            for j, e in zip(ids, ends):
                G[j] = _rot_between(parent @ (e - J[j]), target) @ parent
                parent = G[j]
    return G


def _apply_global_rotations(s: _Sample, G: np.ndarray, weights: np.ndarray) -> _Sample:
    """LBS with rest-relative global rotations G; returns the re-posed sample."""
    J = s.joints
    Jn = J.copy()
    for j in range(1, fmt.NUM_JOINTS):
        p = fmt.PARENTS[j]
        Jn[j] = Jn[p] + G[p] @ (J[j] - J[p])
    t = Jn - np.einsum("jab,jb->ja", G, J)  # x -> G x + t
    Rv = np.einsum("vj,jab->vab", weights, G)
    tv = weights @ t
    verts = np.einsum("vab,vb->va", Rv, s.verts) + tv
    tips = {j: G[j] @ (p - J[j]) + Jn[j] for j, p in s.tips.items()}
    return _Sample(verts, Jn, tips)


def _fit_regressor(verts: np.ndarray, joints: np.ndarray, weights: np.ndarray, template: np.ndarray,
                   dirs: np.ndarray, betas: np.ndarray, n_cand: int = 300):
    """J_regressor (55, V), sum-to-one per joint, local to the joint, exact on the shape space.

    verts (N, V, 3) and joints (N, 55, 3) are the T-posed samples; template (V, 3), dirs (K, V, 3)
    and betas (N, K) their PCA model. A fixed combination of surface points cannot follow a joint
    through every body (fat grows the surface, not the bone), so: (1) the joints are fitted as a
    linear function of the betas, J0 + Jd @ beta (the model's own joint error, returned);
    (2) per joint, a non-negative prior on the nearby vertices (NNLS over the samples) is moved
    the least (minimum-norm) to reproduce J0 and every Jd[:, k] exactly from template and dirs.
    So R @ (template + dirs @ beta) == J0 + Jd @ beta for every beta."""
    from scipy.optimize import nnls

    N, V, _ = verts.shape
    K = dirs.shape[0]
    X = np.concatenate([np.ones((N, 1)), betas], 1)  # (N, 1 + K)
    coef, *_ = np.linalg.lstsq(X, joints.reshape(N, -1), rcond=None)  # (1 + K, 55 * 3)
    lin = (X @ coef).reshape(N, fmt.NUM_JOINTS, 3)
    errs = np.linalg.norm(lin - joints, axis=2)  # (N, 55)
    J0 = coef[0].reshape(fmt.NUM_JOINTS, 3)
    Jd = coef[1:].reshape(K, fmt.NUM_JOINTS, 3)
    R = np.zeros((fmt.NUM_JOINTS, V))
    for j in range(fmt.NUM_JOINTS):
        p = max(fmt.PARENTS[j], 0)
        region = np.nonzero(weights[:, j] + (weights[:, p] if j else 0) > 0.3)[0]
        d = np.linalg.norm(template[region] - J0[j], axis=1)
        cand = region[np.argsort(d)[:n_cand]]
        A = verts[:, cand, :].transpose(0, 2, 1).reshape(N * 3, len(cand))
        big = 1e3  # sum-to-one as a heavy row
        w0, _ = nnls(np.vstack([A, big * np.ones((1, len(cand)))]),
                     np.concatenate([joints[:, j, :].reshape(-1), [big]]), maxiter=50 * len(cand))
        # equality constraints C w = e: template, each direction, sum to one
        C = np.concatenate([template[cand].T, dirs[:, cand, :].transpose(0, 2, 1).reshape(K * 3, -1),
                            np.ones((1, len(cand)))])
        e = np.concatenate([J0[j], Jd[:, j, :].reshape(-1), [1.0]])
        w = w0 + C.T @ np.linalg.lstsq(C @ C.T, e - C @ w0, rcond=None)[0]
        R[j, cand] = w
    return R, errs


def build_free_body(n_samples: int = 256, seed: int = 0, progress=print) -> dict:
    """Return the SMPL-X-format arrays (dict of numpy arrays, ready for ``np.savez_compressed``)."""
    import importlib.metadata

    import torch

    import anny
    from anny.shape_distribution import SimpleShapeDistribution

    t0 = time.time()
    torch.manual_seed(seed)
    model = anny.Anny(rig="makehuman", topology="anny").to(dtype=torch.float64)
    labels, parents = list(model.bone_labels), list(model.bone_parents)
    progress(f"anny model loaded ({time.time() - t0:.1f} s, {model.template_vertices.shape[0]} vertices, "
             f"{len(labels)} bones)")
    dist = SimpleShapeDistribution(
        model, morphological_age_distribution=torch.distributions.Uniform(
            torch.tensor(20.0, dtype=torch.float64), torch.tensor(60.0, dtype=torch.float64)))
    _, pheno = dist.sample(n_samples)
    with torch.no_grad():
        out = model(pose_parameters=None, phenotype_kwargs=pheno, return_bone_ends=True)
    rest_v = out["rest_vertices"].numpy() @ TO_Y_UP.T
    heads = out["rest_bone_heads"].numpy() @ TO_Y_UP.T
    tails = out["rest_bone_tails"].numpy() @ TO_Y_UP.T
    faces = model.faces.numpy().astype(np.int64)
    V = rest_v.shape[1]

    # skin weights: anny's sparse (V, 9) -> merged dense (V, 55)
    bw = model.vertex_bone_weights.numpy()
    bi = model.vertex_bone_indices.numpy()
    b2j = bone_to_joint(labels, parents)
    weights = np.zeros((V, fmt.NUM_JOINTS))
    np.add.at(weights, (np.repeat(np.arange(V), bw.shape[1]), b2j[bi].ravel()), bw.ravel())
    weights /= weights.sum(1, keepdims=True)
    dominant_bone = bi[np.arange(V), bw.argmax(1)]

    jm = joint_bone_map()
    samples = []
    for n in range(n_samples):
        J = np.zeros((fmt.NUM_JOINTS, 3))
        for j, name in enumerate(fmt.JOINT_NAMES):
            b = jm[name]
            if name.endswith("_foot"):
                s = "L" if name.startswith("left") else "R"
                J[j] = np.mean([heads[n, labels.index(f"toe{k}-1.{s}")] for k in range(1, 6)], 0)
            elif name.endswith("_eye_smplhf"):
                J[j] = rest_v[n, weights[:, j] > 0.5].mean(0)  # the eyeball's centre
            else:
                J[j] = heads[n, labels.index(b)]
        tips = {fmt.JOINT_INDEX[nm]: tails[n, labels.index(jm[nm])] for nm in fmt.JOINT_NAMES if nm.endswith("3")
                and any(nm.endswith(f + "3") for f in fmt.FINGERS)}
        s = _Sample(rest_v[n], J, tips)
        s = _apply_global_rotations(s, _tpose_rotations(s), weights)
        shift = s.joints[0].copy()  # pelvis at the origin, as in SMPL-X's template
        samples.append(_Sample(s.verts - shift, s.joints - shift, {k: v - shift for k, v in s.tips.items()}))
    progress(f"{n_samples} samples re-posed to the T-pose ({time.time() - t0:.1f} s)")

    X = np.stack([s.verts for s in samples])  # (N, V, 3)
    Jt = np.stack([s.joints for s in samples])
    mean = X.mean(0)
    U, S, Vt = np.linalg.svd((X - mean).reshape(n_samples, -1), full_matrices=False)
    std = S / np.sqrt(n_samples - 1)
    explained = np.cumsum(S**2) / np.sum(S**2)
    K = 10
    dirs = (Vt[:K] * std[:K, None]).reshape(K, V, 3)
    betas = U[:, :K] * np.sqrt(n_samples - 1)  # (N, K), unit variance
    # signs: beta0 up = taller, beta1 up = more feminine (anny gender 1 = female), others: more weight
    heights = X[:, :, 1].max(1) - X[:, :, 1].min(1)
    ref = {0: heights, 1: pheno["gender"].numpy()}
    for k in range(K):
        r = ref.get(k, pheno["weight"].numpy())
        if np.corrcoef(betas[:, k], r)[0, 1] < 0:
            betas[:, k] *= -1
            dirs[k] *= -1
    corr = {name: [round(float(np.corrcoef(betas[:, k], v)[0, 1]), 3) for k in range(K)]
            for name, v in [("height_m", heights)] + [(p, pheno[p].numpy()) for p in model.phenotype_labels]}
    progress(f"PCA: 10 components explain {explained[K - 1] * 100:.3f}% of the shape variance")

    R, errs = _fit_regressor(X, Jt, weights, mean, dirs, betas)
    worst = np.argsort(-errs.max(0))[:3]
    progress(f"J_regressor fitted; joints linear in betas, error mean {errs.mean() * 1000:.2f} mm, max {errs.max() * 1000:.2f} mm "
             f"(worst: {', '.join(f'{fmt.JOINT_NAMES[j]} {errs[:, j].max() * 1000:.1f}' for j in worst)})")

    # features for smplx's extra-joint vertex ids, found on the mean mesh by geometry + skinning
    I = fmt.JOINT_INDEX
    dom = weights.argmax(1)
    feat: dict[str, int] = {}
    head = np.nonzero(dom == I["head"])[0]
    mid = head[np.abs(mean[head, 0]) < 0.01]
    feat["nose"] = int(mid[np.argmax(mean[mid, 2])])
    feat["lear"] = int(head[np.argmax(mean[head, 0])])
    feat["rear"] = int(head[np.argmin(mean[head, 0])])
    for side, s in (("left", "l"), ("right", "r")):
        eye = np.nonzero(dom == I[f"{side}_eye_smplhf"])[0]
        feat[f"{s}eye"] = int(eye[np.argmax(mean[eye, 2])])
        for finger in fmt.FINGERS:
            j = I[f"{side}_{finger}3"]
            seg = np.nonzero(dom == j)[0]
            d = samples[0].tips[j] - samples[0].joints[j]
            feat[f"{s}{finger}"] = int(seg[np.argmax((mean[seg] - Jt.mean(0)[j]) @ d)])
        S_ = "L" if side == "left" else "R"
        P = "L" if side == "left" else "R"
        for toe, k in (("BigToe", 1), ("SmallToe", 5)):
            tv = np.nonzero(np.isin(dominant_bone, [labels.index(f"toe{k}-{q}.{S_}") for q in (1, 2, 3)
                                                     if f"toe{k}-{q}.{S_}" in labels]))[0]
            feat[f"{P}{toe}"] = int(tv[np.argmax(mean[tv, 2])])
        foot = np.nonzero(dom == I[f"{side}_ankle"])[0]
        low = foot[mean[foot, 1] < mean[foot, 1].min() + 0.006]  # on the sole, most backward
        feat[f"{P}Heel"] = int(low[np.argmin(mean[low, 2])])

    # permutation: new index -> old index, with each feature at smplx's id
    perm = np.full(V, -1)
    for name, vid in fmt.SMPLX_EXTRA_VERTEX_IDS.items():
        perm[vid] = feat[name]
    rest = np.setdiff1d(np.arange(V), perm[perm >= 0])
    perm[perm < 0] = rest
    inv = np.empty(V, np.int64)
    inv[perm] = np.arange(V)

    mean, dirs, weights, R = mean[perm], dirs[:, perm], weights[perm], R[:, perm]
    faces = inv[faces]
    shapedirs = np.zeros((V, 3, 2 * K))  # 10 shape + 10 (zero) expression directions
    shapedirs[:, :, :K] = dirs.transpose(1, 2, 0)

    # placeholder landmarks on the face (smplx needs the keys; we use no facial landmarks)
    fc = mean[faces].mean(1)
    face_faces = np.nonzero(np.all(dom[perm][faces] == I["head"], 1) & (fc[:, 2] > mean[inv[feat["nose"]], 2] - 0.04))[0]
    lmk = face_faces[np.argsort(-fc[face_faces, 2])[:51]]
    info = {
        "name": "diffgrasp-free-body", "builder_version": BUILDER_VERSION,
        "source": "anny (Apache-2.0 code) MakeHuman mesh and rig (CC0 1.0), rig='makehuman', topology='anny'",
        "anny_version": importlib.metadata.version("anny"), "seed": seed, "n_samples": n_samples,
        "phenotypes": "anny SimpleShapeDistribution, morphological age uniform 20-60, gender uniform",
        "pca_explained_10": float(explained[K - 1]), "pca_explained": [float(e) for e in explained[:K]],
        "beta_correlations": corr,
        "joint_regression_error_mm": {"mean": float(errs.mean() * 1000), "max": float(errs.max() * 1000)},
        "build_seconds": round(time.time() - t0, 1),
        "posedirs": "zero", "hands_pca": "identity, mean zero", "landmarks": "placeholder",
    }
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return {
        "v_template": f32(mean), "f": faces.astype(np.uint32), "J_regressor": f32(R),
        "weights": f32(weights),
        "kintree_table": np.stack([np.array([2**32 - 1] + list(fmt.PARENTS[1:])), np.arange(fmt.NUM_JOINTS)]).astype(np.uint32),
        "shapedirs": f32(shapedirs), "posedirs": np.zeros((V, 3, 9 * (fmt.NUM_JOINTS - 1)), np.float32),
        "hands_componentsl": np.eye(45, dtype=np.float32), "hands_componentsr": np.eye(45, dtype=np.float32),
        "hands_meanl": np.zeros(45, np.float32), "hands_meanr": np.zeros(45, np.float32),
        "lmk_faces_idx": lmk.astype(np.int64), "lmk_bary_coords": np.full((len(lmk), 3), 1 / 3, np.float32),
        "dynamic_lmk_faces_idx": np.full((79, 17), lmk[0], np.int64),
        "dynamic_lmk_bary_coords": np.full((79, 17, 3), 1 / 3, np.float32),
        "diffgrasp_info": np.array(json.dumps(info)),
    }


def write_free_body(out_path: str | Path, n_samples: int = 256, seed: int = 0, progress=print) -> Path:
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays = build_free_body(n_samples=n_samples, seed=seed, progress=progress)
    tmp = out.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(out)
    progress(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return out
