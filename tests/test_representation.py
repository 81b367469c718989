import math

import pytest
import torch

from diffgrasp_core import rotations as R
from diffgrasp_core.network import DiffGraspNet, NetworkConfig
from diffgrasp_core.representation import (MOTION_DIM, OBJ_DIM, CanonicalFrame, NormStats, identity_condition,
                                           object_condition, pack_motion, split_object_condition, unpack_motion)


def _rand_rot(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return R.axis_angle_to_matrix(torch.randn(*shape, 3, generator=g, dtype=torch.float64))


def test_motion_pack_unpack_round_trip():
    rot = _rand_rot(2, 30, 55)
    transl = torch.randn(2, 30, 3, dtype=torch.float64)
    kappa = torch.randn(2, 30, 2, 3, dtype=torch.float64)
    x = pack_motion(transl, rot, kappa)
    assert x.shape == (2, 30, MOTION_DIM) == (2, 30, 339)
    u = unpack_motion(x)
    assert torch.allclose(u["rotmats"], rot, atol=1e-12)
    assert torch.equal(u["transl"], transl) and torch.equal(u["kappa"], kappa)


def test_object_condition():
    rot = _rand_rot(30, seed=1)
    t = torch.randn(30, 3, dtype=torch.float64)
    c = torch.tensor([0.01, 0.02, 0.05], dtype=torch.float64)
    W = object_condition(rot, t, c)
    assert W.shape == (30, OBJ_DIM)
    s = split_object_condition(W)
    assert torch.allclose(s["rotmats"], rot, atol=1e-12) and torch.allclose(s["centroid"], (rot @ c) + t)
    S = identity_condition([0.5] * 10, "female")
    assert S.shape == (13,) and S[12] == 1 and S[10] == 0
    with pytest.raises(ValueError, match="unknown gender"):
        identity_condition([0] * 10, "x")


def test_canonical_frame_round_trip_and_facing():
    # a body facing +x standing at (1, 2): global orient = Rz(+90) @ Rx(+90)
    go = R.axis_angle_to_matrix(torch.tensor([0, 0, math.pi / 2], dtype=torch.float64)) @ \
        R.axis_angle_to_matrix(torch.tensor([math.pi / 2, 0, 0], dtype=torch.float64))
    assert torch.allclose(go[:, 2], torch.tensor([1.0, 0, 0], dtype=torch.float64), atol=1e-12)
    cf = CanonicalFrame.facing(go, torch.tensor([1.0, 2.0, 0.9], dtype=torch.float64))
    go_c, tr_c = cf.body(go[None], torch.tensor([[1.0, 2.0, 0.9]], dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    assert torch.allclose(go_c[0][:, 2], torch.tensor([0, -1.0, 0], dtype=torch.float64), atol=1e-12)  # faces -y
    assert torch.allclose(tr_c[0], torch.tensor([0, 0, 0.9], dtype=torch.float64), atol=1e-12)
    p = torch.randn(10, 3, dtype=torch.float64)
    inv = cf.inverse()
    assert torch.allclose(inv.points(cf.points(p)), p, atol=1e-12)
    Rm = _rand_rot(4, seed=2)
    assert torch.allclose(inv.rotations(cf.rotations(Rm)), Rm, atol=1e-12)
    # the body transform keeps the mesh rigid: pelvis moves as a point when J0 != 0
    J0 = torch.tensor([0.0, -0.3, 0.02], dtype=torch.float64)
    tr = torch.randn(3, dtype=torch.float64)
    g2, t2 = cf.body(go, tr, J0)
    pelvis = go @ J0 * 0 + J0 + tr
    assert torch.allclose(t2 + J0, cf.points(pelvis[None])[0], atol=1e-12)


def test_norm_stats_save_load(tmp_path):
    st = NormStats.compute(torch.randn(50, MOTION_DIM), torch.randn(50, OBJ_DIM), torch.randn(100, 3))
    st.save(tmp_path / "stats.safetensors")
    st2 = NormStats.load(tmp_path / "stats.safetensors")
    x = torch.randn(3, MOTION_DIM)
    assert torch.allclose(st2.denorm_motion(st2.norm_motion(x)), x, atol=1e-5)
    with pytest.raises(ValueError, match="shape"):
        NormStats.from_state_dict({**st.state_dict(), "obj_mean": torch.zeros(5)})


def test_network_shapes_config_and_ablation():
    cfg = NetworkConfig.preset("tiny")
    assert NetworkConfig.from_dict(__import__("json").loads(cfg.to_json())) == cfg
    with pytest.raises(ValueError, match="unknown network config"):
        NetworkConfig.from_dict({"d_model": 64, "wings": 2})
    with pytest.raises(ValueError, match="unknown preset"):
        NetworkConfig.preset("huge")
    for pe in (True, False):
        net = DiffGraspNet(NetworkConfig.preset("tiny", part_pe=pe)).eval()
        B = 3
        out = net(torch.randn(B, 30, MOTION_DIM), torch.tensor([0, 500, 999]), torch.randn(B, 30, OBJ_DIM),
                  torch.randn(B, 30, 1024, 3), torch.randn(B, 13))
        assert out.shape == (B, 30, MOTION_DIM) and out.dtype == torch.float32 and torch.isfinite(out).all()
    # encoding once and denoising many times gives the same as the full forward
    net = DiffGraspNet(NetworkConfig.preset("tiny")).eval()
    args = (torch.randn(1, 30, OBJ_DIM), torch.randn(1, 30, 1024, 3), torch.randn(1, 13))
    x, n = torch.randn(1, 30, MOTION_DIM), torch.tensor([7])
    with torch.no_grad():
        assert torch.allclose(net(x, n, *args), net.denoise(x, n, net.encode(*args)), atol=1e-6)


def test_cached_cross_attention_equals_the_decoder():
    torch.manual_seed(0)
    net = DiffGraspNet(NetworkConfig.preset("tiny", heads=2, dec_layers=2)).eval()
    obj, bps, ident = torch.randn(3, 30, 12), torch.randn(3, 30, 1024, 3), torch.randn(3, 13)
    x, n = torch.randn(3, 30, 339), torch.tensor([5, 500, 999])
    with torch.no_grad():
        mem = net.encode(obj, bps, ident)
        a = net.denoise(x, n, mem)
        b = net.denoise_cached(x, n, net.memory_kv(mem))
    assert torch.allclose(a, b, atol=1e-5)
