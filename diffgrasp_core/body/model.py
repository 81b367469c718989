"""Load an SMPL-X-format ``.npz`` and skin it: joints only, a vertex subset, or the full mesh.

Reads the free body bundled in ``models/body`` or a user's real ``SMPLX_{NEUTRAL,MALE,FEMALE}.npz``
(the files from smpl-x.is.tue.mpg.de drop in unchanged). The maths is smplx's ``lbs`` written
once, batched over any leading dims ``(B, T, ...)`` and differentiable; the joints-only path
regresses the rest joints straight from betas (``J_regressor @ shapedirs`` precomputed), so it
never touches the 10k+ vertices.
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..resources import shared
from . import smplx_format as fmt

ENV_VAR = "DIFFGRASP_SMPLX_DIR"
BUNDLED_BODY_DIR = shared("models", "body")


class BodyModelError(ValueError):
    """A body model file could not be found or read; the message says what to do."""


def find_model_file(path: str | os.PathLike | None = None, gender: str = "neutral") -> Path:
    """Resolve the SMPL-X ``.npz`` to load.

    ``path`` may be a file, or a folder holding ``SMPLX_<GENDER>.npz`` directly or in a
    ``smplx/`` subfolder (the layout ``smplx.create`` expects). Without ``path``, the folder in
    ``$DIFFGRASP_SMPLX_DIR`` is used, else the bundled free body."""
    g = str(gender).lower()
    if g not in fmt.GENDERS:
        raise BodyModelError(f"unknown gender {gender!r}: use one of {', '.join(fmt.GENDERS)}")
    source = "argument"
    if path is None and os.environ.get(ENV_VAR):
        path, source = os.environ[ENV_VAR], f"${ENV_VAR}"
    if path is None:
        path, source = BUNDLED_BODY_DIR, "bundled free body"
    p = Path(path).expanduser()
    if p.is_file():
        return p
    if not p.exists():
        raise BodyModelError(
            f"body model folder {p} ({source}) does not exist: pass a folder holding "
            f"smplx/SMPLX_{g.upper()}.npz (real SMPL-X files from smpl-x.is.tue.mpg.de), "
            f"or unset ${ENV_VAR} to use the bundled free body"
        )
    name = f"SMPLX_{g.upper()}.npz"
    for cand in (p / "smplx" / name, p / name):
        if cand.is_file():
            return cand
    hint = ""
    if g != "neutral" and (p / "smplx" / "SMPLX_NEUTRAL.npz").is_file():
        hint = " (this folder has only the neutral body; the free body has no genders: use " \
               "gender='neutral', or real SMPL-X files for male/female)"
    raise BodyModelError(
        f"no {name} in {p} or {p / 'smplx'} ({source}){hint}: put the SMPL-X model files "
        f"there as smplx/{name}"
    )


@dataclass(frozen=True)
class BodyModelData:
    """The arrays of one SMPL-X-format file (numpy, float64 where real-valued)."""
    path: Path
    v_template: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3) int
    J_regressor: np.ndarray  # (J, V)
    weights: np.ndarray  # (V, J)
    parents: np.ndarray  # (J,) int, parents[0] = -1
    shapedirs: np.ndarray  # (V, 3, NB)
    posedirs: np.ndarray | None  # (V, 3, 9 (J-1)) or None when all zero
    info: dict  # the free body's provenance record, {} for other files

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]


def read_model_file(path: str | os.PathLike, num_betas: int = 10) -> BodyModelData:
    """Read and validate an SMPL-X-format ``.npz``; raises ``BodyModelError`` with the file name
    and what is wrong. Never unpickles (object arrays in real SMPL-X files are not read)."""
    p = Path(path)
    if p.suffix.lower() == ".pkl":
        raise BodyModelError(
            f"{p}: .pkl body models are not read (they need unpickling); use the .npz files of "
            "the SMPL-X download (SMPLX_NEUTRAL.npz etc.)"
        )
    try:
        npz = np.load(p, allow_pickle=False)
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise BodyModelError(f"{p}: not a readable .npz file ({e}); re-download or rebuild it") from e
    with npz:
        missing = [k for k in fmt.REQUIRED_KEYS if k not in npz.files]
        if missing:
            raise BodyModelError(
                f"{p}: missing key(s) {', '.join(missing)}; this is not an SMPL-X model file "
                "(expected v_template, f, J_regressor, weights, kintree_table, shapedirs, posedirs)"
            )
        try:
            arr = {k: np.asarray(npz[k]) for k in fmt.REQUIRED_KEYS}
            info = json.loads(str(npz["diffgrasp_info"])) if "diffgrasp_info" in npz.files else {}
        except (ValueError, zipfile.BadZipFile, OSError, EOFError) as e:
            raise BodyModelError(f"{p}: a key could not be read ({e}); the file is damaged") from e
    v = arr["v_template"].astype(np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise BodyModelError(f"{p}: v_template has shape {v.shape}, expected (V, 3)")
    V = v.shape[0]
    kt = arr["kintree_table"]
    if kt.ndim != 2 or kt.shape[0] != 2 or kt.shape[1] != fmt.NUM_JOINTS:
        raise BodyModelError(
            f"{p}: kintree_table has shape {kt.shape}, expected (2, {fmt.NUM_JOINTS}); "
            "only SMPL-X models (55 joints) are supported, not SMPL or SMPL+H"
        )
    parents = kt[0].astype(np.int64)
    parents[0] = -1  # real files store 2**32-1 for the root
    if not np.array_equal(parents, np.array(fmt.PARENTS)):
        raise BodyModelError(f"{p}: kintree_table parents differ from SMPL-X's joint tree")
    checks = {
        "f": (arr["f"], (None, 3)),
        "J_regressor": (arr["J_regressor"], (fmt.NUM_JOINTS, V)),
        "weights": (arr["weights"], (V, fmt.NUM_JOINTS)),
    }
    for k, (a, shape) in checks.items():
        if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            raise BodyModelError(f"{p}: {k} has shape {a.shape}, expected {shape} (V = {V})")
    sd = arr["shapedirs"]
    if sd.ndim != 3 or sd.shape[:2] != (V, 3):
        raise BodyModelError(f"{p}: shapedirs has shape {sd.shape}, expected ({V}, 3, K)")
    if sd.shape[2] < num_betas:
        raise BodyModelError(f"{p}: shapedirs has {sd.shape[2]} components, {num_betas} betas asked")
    pd = arr["posedirs"]
    npose = 9 * (fmt.NUM_JOINTS - 1)
    if pd.shape == (V, 3, npose):
        pass
    elif pd.ndim == 2 and pd.shape == (V * 3, npose):
        pd = pd.reshape(V, 3, npose)
    else:
        raise BodyModelError(f"{p}: posedirs has shape {pd.shape}, expected ({V}, 3, {npose})")
    faces = arr["f"].astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        raise BodyModelError(f"{p}: face indices out of range for {V} vertices")
    return BodyModelData(
        path=p, v_template=v, faces=faces,
        J_regressor=arr["J_regressor"].astype(np.float64), weights=arr["weights"].astype(np.float64),
        parents=parents, shapedirs=sd[:, :, :num_betas].astype(np.float64),
        posedirs=None if not np.any(pd) else pd.astype(np.float64), info=info,
    )


@dataclass
class BodyOutput:
    joints: torch.Tensor  # (..., 55, 3) posed joints, world
    vertices: torch.Tensor | None  # (..., n, 3) posed vertices (all or the asked subset)
    transforms: torch.Tensor  # (..., 55, 4, 4) joint transforms relative to the rest pose


class BodyModel(torch.nn.Module):
    """Differentiable SMPL-X skinning.

    ``forward(rotmats, betas, transl, vertices=...)``:
      rotmats (..., 55, 3, 3) local joint rotations (joint 0 = global orientation, about the
      pelvis); betas (..., NB), broadcastable against the leading dims (e.g. (B, 1, 10) for
      (B, T)); transl (..., 3) or None. ``vertices``: None -> joints only; "all" -> full mesh;
      a LongTensor of vertex ids -> that subset (e.g. ``model.vertex_set('hands')``).
    """

    def __init__(self, data: BodyModelData, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.data_path = data.path
        self.info = data.info
        t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731
        self.register_buffer("v_template", t(data.v_template), persistent=False)
        self.register_buffer("shapedirs", t(data.shapedirs), persistent=False)
        self.register_buffer("weights", t(data.weights), persistent=False)
        self.register_buffer("J_template", t(data.J_regressor @ data.v_template), persistent=False)
        self.register_buffer(
            "J_shapedirs", t(np.einsum("jv,vck->jck", data.J_regressor, data.shapedirs)), persistent=False
        )
        self.register_buffer("parents", torch.as_tensor(data.parents), persistent=False)
        self.register_buffer(
            "posedirs", None if data.posedirs is None else t(data.posedirs), persistent=False
        )
        self.register_buffer("faces", torch.as_tensor(data.faces), persistent=False)
        self.num_betas = data.shapedirs.shape[2]
        self._sets = _derive_vertex_sets(data)
        # tree levels for batched forward kinematics, for the whole tree and for its first 22
        # joints (the body without jaw, eyes and fingers: what the generator's IK needs)
        par = [int(p) for p in data.parents]
        self._levels_by_n = {n: _tree_levels(par[:n]) for n in (len(par), fmt.NUM_BODY_JOINTS + 1)}

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    # --- vertex sets, from the skin weights of the loaded file (never hard-coded ids) ---
    def vertex_set(self, name: str) -> torch.Tensor:
        """Vertex ids of a named set: 'left_hand', 'right_hand', 'hands', 'left_sole',
        'right_sole', 'soles', 'left_foot', 'right_foot', 'feet', 'hands_soles'."""
        if name not in self._sets:
            raise KeyError(f"unknown vertex set {name!r}; known: {', '.join(sorted(self._sets))}")
        return torch.as_tensor(self._sets[name], device=self.v_template.device)

    # --- skinning ---
    def rest_joints(self, betas: torch.Tensor) -> torch.Tensor:
        """(..., NB) -> (..., 55, 3) rest-pose joints of that shape."""
        return self.J_template + torch.einsum("jck,...k->...jc", self.J_shapedirs, betas)

    def forward_kinematics(self, rotmats: torch.Tensor, rest_joints: torch.Tensor):
        """rotmats (..., n, 3, 3), rest_joints (..., >= n, 3) -> posed joints (..., n, 3) and the
        rest-relative transforms A (..., n, 4, 4) (smplx's batch_rigid_transform), for the whole
        tree (n = 55) or the body without jaw, eyes and fingers (n = 22, the generator's IK)."""
        n = rotmats.shape[-3]
        if n not in self._levels_by_n or rest_joints.shape[-2] < n:
            raise ValueError(f"forward kinematics takes {sorted(self._levels_by_n)} joints, got {n}")
        rest_joints = rest_joints[..., :n, :]
        if rotmats.shape[:-3] != rest_joints.shape[:-2]:  # (broadcast_shapes costs ~10 ms on CPU)
            lead = torch.broadcast_shapes(rotmats.shape[:-3], rest_joints.shape[:-2])
            rotmats = rotmats.expand(lead + rotmats.shape[-3:])
            rest_joints = rest_joints.expand(lead + rest_joints.shape[-2:])
        parents = self.parents[:n]
        rel = torch.cat([rest_joints[..., :1, :], rest_joints[..., 1:, :] - rest_joints[..., parents[1:], :]], -2)
        # one batched step per depth of the tree (10 for SMPL-X) instead of one per joint
        # (a joint's parent is one level up: each level reads only the previous one, and the
        # levels are concatenated once at the end, which keeps autograd's graph small)
        Rs, Js = [rotmats[..., :1, :, :]], [rel[..., :1, :]]
        levels, inv = self._levels_by_n[n]
        for idx, par_pos in levels:
            Rp = Rs[-1][..., par_pos, :, :]
            Js.append(Js[-1][..., par_pos, :] + (Rp @ rel[..., idx, :, None])[..., 0])
            Rs.append(Rp @ rotmats[..., idx, :, :])
        R = torch.cat(Rs, -3)[..., inv, :, :]  # back to joint order
        joints = torch.cat(Js, -2)[..., inv, :]
        # A maps a rest-pose point x to R (x - J_rest) + J_posed
        t = joints - (R @ rest_joints[..., None])[..., 0]
        bottom = R.new_zeros(R.shape[:-2] + (1, 4))
        bottom[..., 0, 3] = 1.0
        A = torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2)
        return joints, A

    def forward(self, rotmats: torch.Tensor, betas: torch.Tensor, transl: torch.Tensor | None = None,
                vertices: str | torch.Tensor | None = None) -> BodyOutput:
        if rotmats.shape[-3:] != (fmt.NUM_JOINTS, 3, 3):
            raise ValueError(f"rotmats must be (..., 55, 3, 3), got {tuple(rotmats.shape)}")
        if betas.shape[-1] != self.num_betas:
            raise ValueError(f"betas must have {self.num_betas} components, got {betas.shape[-1]}")
        joints, A = self.forward_kinematics(rotmats, self.rest_joints(betas))
        verts = None
        if vertices is not None:
            idx = None if isinstance(vertices, str) and vertices == "all" else vertices
            if isinstance(vertices, str) and vertices != "all":
                idx = self.vertex_set(vertices)
            verts = self._skin(rotmats, betas, A, idx)
        if transl is not None:
            joints = joints + transl[..., None, :]
            if verts is not None:
                verts = verts + transl[..., None, :]
        return BodyOutput(joints=joints, vertices=verts, transforms=A)

    def _skin(self, rotmats, betas, A, idx):
        vt, sd, w = self.v_template, self.shapedirs, self.weights
        if idx is not None:
            vt, sd, w = vt[idx], sd[idx], w[idx]
        v = vt + torch.einsum("vck,...k->...vc", sd, betas)  # (..., n, 3)
        lead = A.shape[:-3]
        if (self.posedirs is None and v.dim() - 2 == len(lead) and len(lead) >= 1 and v.shape[-3] == 1
                and lead[-1] > 1):
            return self._skin_shared(v, w, A)
        if self.posedirs is not None:
            pd = self.posedirs if idx is None else self.posedirs[idx]
            eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device)
            feat = (rotmats[..., 1:, :, :] - eye).flatten(-3)  # (..., 486)
            v = v + torch.einsum("vcp,...p->...vc", pd, feat)
        T = torch.einsum("vj,...jab->...vab", w, A[..., :3, :])  # (..., n, 3, 4)
        v = v.expand(T.shape[:-2] + (3,))
        return (T[..., :3] @ v[..., None])[..., 0] + T[..., 3]

    @staticmethod
    def _skin_shared(v, w, A):
        """Linear blend skinning when the frames (the last leading dim) share one rest shape:
        posed[v] = sum_j w_vj A_j [v; 1] as one matrix product per leading item,
        (n, 55 * 4) @ (55 * 4, frames * 3), instead of a 3 x 4 transform per vertex and frame
        (small inner dims broadcast slowly on CPUs; same result to float rounding)."""
        lead = A.shape[:-3]
        F, J_ = lead[-1], A.shape[-3]
        n = v.shape[-2]
        pre = lead[:-1]
        vb = v.expand(pre + (1, n, 3)).reshape(-1, n, 3)
        P = vb.shape[0]
        vh = torch.cat([vb, torch.ones_like(vb[..., :1])], -1)  # (P, n, 4)
        M = (w[None, :, :, None] * vh[:, :, None, :]).reshape(P, n, J_ * 4)
        Ab = A[..., :3, :].reshape(P, F, J_, 3, 4).permute(0, 2, 4, 1, 3).reshape(P, J_ * 4, F * 3)
        out = torch.bmm(M.to(Ab.dtype), Ab).reshape(P, n, F, 3).transpose(1, 2)
        return out.reshape(lead + (n, 3))


def _tree_levels(par: list[int]):
    """Per depth of the kinematic tree: (joint ids, their parents' positions in the level
    above), and the inverse of the order the levels concatenate to."""
    depth = [0] * len(par)
    for j in range(1, len(par)):
        depth[j] = depth[par[j]] + 1
    order, levels, prev = [0], [], [0]
    for d in range(1, max(depth, default=0) + 1):
        idx = [j for j in range(len(par)) if depth[j] == d]
        levels.append((idx, [prev.index(par[j]) for j in idx]))
        order += idx
        prev = idx
    return levels, [order.index(j) for j in range(len(par))]


def _derive_vertex_sets(data: BodyModelData) -> dict[str, np.ndarray]:
    """Hand, foot and sole vertex sets from skin weights (+ rest geometry for the soles)."""
    w = data.weights
    sets: dict[str, np.ndarray] = {}
    for side, wrist, hand, ankle, foot in (
        ("left", fmt.LEFT_WRIST, fmt.LEFT_HAND_JOINTS, 7, 10),
        ("right", fmt.RIGHT_WRIST, fmt.RIGHT_HAND_JOINTS, 8, 11),
    ):
        sets[f"{side}_hand"] = np.nonzero(w[:, [wrist, *hand]].sum(1) > 0.5)[0]
        foot_ids = np.nonzero(w[:, [ankle, foot]].sum(1) > 0.5)[0]
        sets[f"{side}_foot"] = foot_ids
        # soles: foot vertices within 1.5 cm of the foot's lowest point at rest (y-up canonical)
        y = data.v_template[foot_ids, 1]
        sets[f"{side}_sole"] = foot_ids[y < y.min() + 0.015]
    sets["hands"] = np.concatenate([sets["left_hand"], sets["right_hand"]])
    sets["feet"] = np.concatenate([sets["left_foot"], sets["right_foot"]])
    sets["soles"] = np.concatenate([sets["left_sole"], sets["right_sole"]])
    sets["hands_soles"] = np.concatenate([sets["hands"], sets["soles"]])
    return sets


def load_body_model(path: str | os.PathLike | None = None, gender: str = "neutral",
                    num_betas: int = 10, dtype: torch.dtype = torch.float32,
                    device: str | torch.device = "cpu") -> BodyModel:
    """Find, read and wrap a body model (see ``find_model_file`` for ``path``)."""
    return BodyModel(read_model_file(find_model_file(path, gender), num_betas), dtype=dtype).to(device)
