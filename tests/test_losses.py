import pytest
import torch
import trimesh

from diffgrasp_core.geometry import object_from_arrays
from diffgrasp_core.losses import HAND_JOINTS, LossConfig, diffgrasp_losses, posed_joints
from diffgrasp_core.representation import MOTION_DIM, OBJ_DIM, NormStats, object_condition, pack_motion, WRISTS
from diffgrasp_core.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def setup():
    from diffgrasp_core.body.model import load_body_model

    body = load_body_model()
    T = 6
    g = torch.Generator().manual_seed(0)
    rm = axis_angle_to_matrix(torch.randn(1, T, 55, 3, generator=g) * 0.2)
    transl = torch.zeros(1, T, 3)
    betas = torch.zeros(1, 10)
    joints = body(rm, betas[:, None], transl).joints
    # a big box whose +x face is a plane 10 cm beyond the body's right side (x = min joint x - 0.1)
    face_x = float(joints[..., 0].min()) - 0.1
    box = trimesh.creation.box(extents=(1.0, 3.0, 3.0))
    box.apply_translation([face_x - 0.5, 0, 0])
    geom = object_from_arrays(box.vertices, box.faces, "wall")
    grid = geom.sdf_grid(96, padding=0.5)
    W = object_condition(torch.eye(3).expand(T, 3, 3), torch.zeros(T, 3), torch.as_tensor(geom.centroid, dtype=torch.float32))[None]
    kappa = joints[:, :, list(WRISTS)] - W[:, :, None, 0:3]
    x0 = pack_motion(transl, rm, kappa)
    stats = NormStats(torch.zeros(MOTION_DIM), torch.ones(MOTION_DIM), torch.zeros(OBJ_DIM), torch.ones(OBJ_DIM), torch.tensor(1.0))
    contact = torch.zeros(1, T, 2)
    contact[0, :, 1] = 1  # right hand in contact
    batch = {"obj": W, "betas": betas, "contact": contact, "joints": joints}
    sdf = (grid.values[None], grid.lo[None], grid.hi[None])
    return body, x0, batch, stats, sdf, face_x


def test_zero_when_prediction_equals_truth(setup):
    body, x0, batch, stats, sdf, _ = setup
    out = diffgrasp_losses(x0, x0, batch, stats, body, sdf, LossConfig())
    for k in ("diff", "recon", "inter", "total"):
        assert float(out[k]) == pytest.approx(0.0, abs=1e-7), k  # float32 6D round trip


def test_known_values_for_a_translation(setup):
    body, x0, batch, stats, sdf, face_x = setup
    d = 0.01
    x0_hat = x0.clone()
    x0_hat[..., 0] += d  # move the whole body 1 cm along +x, kappa unchanged
    cfg = LossConfig(alpha=20.0)
    out = diffgrasp_losses(x0_hat, x0, batch, stats, body, sdf, cfg)
    assert float(out["diff"]) == pytest.approx(d * d / MOTION_DIM, rel=1e-5)
    # every hand joint moved by d; the wrist from kappa did not move: recon = d^2 per contact pair
    assert float(out["recon"]) == pytest.approx(d * d, rel=1e-3)
    # interaction: right hand only; every joint's distance to the wall grew by d
    J = batch["joints"][0][:, list(HAND_JOINTS[1])]
    dist = J[..., 0] - face_x
    expect = (torch.exp(-20.0 * dist) * d).sum() / (J.shape[0] * 16)
    assert float(out["inter"]) == pytest.approx(float(expect), rel=0.05)
    assert float(out["total"]) == pytest.approx(float(out["diff"] + 2 * out["recon"] + out["inter"]), rel=1e-6)


def test_contact_awareness_and_switches(setup):
    body, x0, batch, stats, sdf, _ = setup
    x0_hat = x0.clone()
    x0_hat[..., 0] += 0.01
    no_contact = {**batch, "contact": torch.zeros_like(batch["contact"])}
    out = diffgrasp_losses(x0_hat, x0, no_contact, stats, body, sdf, LossConfig())
    assert float(out["recon"]) == 0 and float(out["inter"]) == 0
    simple = diffgrasp_losses(x0_hat, x0, no_contact, stats, body, sdf, LossConfig(contact_aware=False))
    assert float(simple["recon"]) == pytest.approx(1e-4, rel=1e-3)  # every frame, both hands
    off = diffgrasp_losses(x0_hat, x0, batch, stats, body, sdf, LossConfig(w_recon=0, w_inter=0))
    assert float(off["recon"]) == 0 and float(off["inter"]) == 0 and float(off["total"]) == pytest.approx(float(off["diff"]))
    with pytest.raises(ValueError):
        LossConfig(w_recon=-1)


def test_gradients_flow_to_the_prediction(setup):
    body, x0, batch, stats, sdf, _ = setup
    x0_hat = (x0 + 0.01 * torch.randn_like(x0)).requires_grad_()
    out = diffgrasp_losses(x0_hat, x0, batch, stats, body, sdf, LossConfig(w_diff=0))
    out["total"].backward()
    assert torch.isfinite(x0_hat.grad).all() and x0_hat.grad.abs().sum() > 0
    assert posed_joints(body, x0, batch["betas"]).shape == (1, 6, 55, 3)
