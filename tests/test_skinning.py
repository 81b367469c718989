"""Our skinning against smplx (the test oracle), and its three speeds against each other."""
import numpy as np
import pytest
import torch

from diffgrasp_core import rotations as R
from diffgrasp_core.body.model import BodyModel, read_model_file

from .conftest import FREE_BODY, need

smplx = need("smplx")


def _smplx_forward(sm, pose, betas, transl):
    B = pose.shape[0]
    return sm(betas=betas, global_orient=pose[:, 0], body_pose=pose[:, 1:22].reshape(B, -1),
              jaw_pose=pose[:, 22], leye_pose=pose[:, 23], reye_pose=pose[:, 24],
              left_hand_pose=pose[:, 25:40].reshape(B, -1), right_hand_pose=pose[:, 40:55].reshape(B, -1),
              transl=transl, expression=torch.zeros(B, 10, dtype=pose.dtype))


def _random_inputs(B, seed, scale=0.4):
    g = torch.Generator().manual_seed(seed)
    pose = torch.randn(B, 55, 3, generator=g, dtype=torch.float64) * scale
    betas = torch.randn(B, 10, generator=g, dtype=torch.float64) * 1.5
    transl = torch.randn(B, 3, generator=g, dtype=torch.float64)
    return pose, betas, transl


def _compare(model_dir, ours, seed):
    sm = smplx.create(str(model_dir), model_type="smplx", use_pca=False, flat_hand_mean=True,
                      num_betas=10, dtype=torch.float64)
    pose, betas, transl = _random_inputs(6, seed)
    ref = _smplx_forward(sm, pose, betas, transl)
    out = ours(R.axis_angle_to_matrix(pose), betas, transl, vertices="all")
    assert (out.vertices - ref.vertices).abs().max() < 1e-5
    assert (out.joints - ref.joints[:, :55]).abs().max() < 1e-5


def test_matches_smplx_on_free_body(body64):
    _compare(FREE_BODY.parents[1], body64, seed=0)


def test_matches_smplx_with_nonzero_posedirs(tmp_path, body_data):
    """Real SMPL-X files have pose correctives: make a copy of the free body with random ones."""
    arrays = dict(np.load(FREE_BODY))
    rng = np.random.default_rng(0)
    V = arrays["v_template"].shape[0]
    arrays["posedirs"] = (rng.standard_normal((V, 3, 486)) * 1e-3).astype(np.float32)
    (tmp_path / "smplx").mkdir()
    np.savez(tmp_path / "smplx" / "SMPLX_NEUTRAL.npz", **arrays)
    data = read_model_file(tmp_path / "smplx" / "SMPLX_NEUTRAL.npz")
    assert data.posedirs is not None
    assert body_data.posedirs is None  # the free body's are zero and skipped
    _compare(tmp_path, BodyModel(data, dtype=torch.float64), seed=1)


def test_subset_and_joints_only_agree_with_full(body64):
    pose, betas, transl = _random_inputs(3, 2)
    rm = R.axis_angle_to_matrix(pose)
    full = body64(rm, betas, transl, vertices="all")
    for name in ("hands", "soles", "hands_soles", "left_hand"):
        idx = body64.vertex_set(name)
        sub = body64(rm, betas, transl, vertices=idx)
        assert torch.allclose(sub.vertices, full.vertices[:, idx], atol=1e-12)
        assert torch.allclose(body64(rm, betas, transl, vertices=name).vertices, sub.vertices)
    only = body64(rm, betas, transl)
    assert only.vertices is None
    assert torch.allclose(only.joints, full.joints, atol=1e-12)


def test_leading_dims_and_beta_broadcast(body64):
    pose, betas, transl = _random_inputs(6, 3)
    rm = R.axis_angle_to_matrix(pose).reshape(2, 3, 55, 3, 3)
    b = betas[:2, None, :]  # one shape per sequence, (B, 1, 10) for (B, T)
    out = body64(rm, b, transl.reshape(2, 3, 3), vertices="hands")
    assert out.joints.shape == (2, 3, 55, 3)
    flat = body64(rm.reshape(6, 55, 3, 3), b.expand(2, 3, 10).reshape(6, 10), transl, vertices="hands")
    assert torch.allclose(out.vertices.reshape(6, -1, 3), flat.vertices, atol=1e-12)


def test_gradients_finite_difference(body64):
    g = torch.Generator().manual_seed(4)
    pose = (torch.randn(2, 55, 3, generator=g, dtype=torch.float64) * 0.3).requires_grad_()
    betas = torch.randn(2, 10, generator=g, dtype=torch.float64, requires_grad=True)
    transl = torch.randn(2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    idx = body64.vertex_set("right_hand")[::80]

    def f(p, b, t):
        out = body64(R.axis_angle_to_matrix(p), b, t, vertices=idx)
        return out.vertices, out.joints

    assert torch.autograd.gradcheck(f, (pose, betas, transl), eps=1e-6, atol=1e-5)


def test_bad_shapes_raise(body64):
    with pytest.raises(ValueError, match="rotmats"):
        body64(torch.zeros(2, 54, 3, 3, dtype=torch.float64), torch.zeros(2, 10, dtype=torch.float64))
    with pytest.raises(ValueError, match="betas"):
        body64(torch.eye(3, dtype=torch.float64).expand(55, 3, 3), torch.zeros(8, dtype=torch.float64))
    with pytest.raises(KeyError, match="unknown vertex set"):
        body64.vertex_set("tail")

