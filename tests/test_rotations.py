import math

import torch

from diffgrasp_core import rotations as R


def _random_aa(n, gen, max_angle=math.pi * 0.999):
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=torch.float64), dim=-1)
    angle = torch.rand(n, 1, generator=gen, dtype=torch.float64) * max_angle
    return axis * angle


def test_matrix_is_rotation_and_matches_series():
    g = torch.Generator().manual_seed(0)
    aa = _random_aa(500, g)
    m = R.axis_angle_to_matrix(aa)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(m @ m.transpose(-1, -2), eye.expand_as(m), atol=1e-12)
    assert torch.allclose(torch.linalg.det(m), torch.ones(500, dtype=torch.float64), atol=1e-12)
    # against the matrix exponential of the skew matrix
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(-1, 3, 3)
    assert torch.allclose(m, torch.linalg.matrix_exp(K), atol=1e-10)


def test_round_trips_including_near_zero_and_near_pi():
    g = torch.Generator().manual_seed(1)
    aa = torch.cat([_random_aa(300, g), _random_aa(20, g, 1e-7), _random_aa(20, g) * 0 + torch.tensor([0, 0, 1e-9], dtype=torch.float64),
                    torch.nn.functional.normalize(torch.randn(20, 3, generator=g, dtype=torch.float64), dim=-1) * (math.pi - 1e-4)])
    m = R.axis_angle_to_matrix(aa)
    assert torch.allclose(R.axis_angle_to_matrix(R.matrix_to_axis_angle(m)), m, atol=1e-7)
    q = R.matrix_to_quaternion(m)
    assert torch.allclose(R.quaternion_to_matrix(q), m, atol=1e-10)
    assert torch.allclose(R.quaternion_to_matrix(R.axis_angle_to_quaternion(aa)), m, atol=1e-10)
    assert torch.allclose(R.axis_angle_to_matrix(R.quaternion_to_axis_angle(q)), m, atol=1e-7)
    assert torch.allclose(R.rot6d_to_matrix(R.matrix_to_rot6d(m)), m, atol=1e-12)
    # axis-angle itself comes back for angles below pi
    small = aa.norm(dim=-1) < math.pi - 1e-3
    assert torch.allclose(R.matrix_to_axis_angle(m)[small], aa[small], atol=1e-8)


def test_rot6d_projects_any_input_to_a_rotation():
    g = torch.Generator().manual_seed(2)
    m = R.rot6d_to_matrix(torch.randn(100, 6, generator=g, dtype=torch.float64))
    assert torch.allclose(m @ m.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(m), atol=1e-12)
    assert torch.allclose(torch.linalg.det(m), torch.ones(100, dtype=torch.float64), atol=1e-12)


def test_gradients_finite_difference():
    g = torch.Generator().manual_seed(3)
    aa = _random_aa(5, g).requires_grad_()
    assert torch.autograd.gradcheck(R.axis_angle_to_matrix, (aa,))
    near0 = (torch.randn(3, 3, generator=g, dtype=torch.float64) * 1e-6).requires_grad_()
    assert torch.autograd.gradcheck(R.axis_angle_to_matrix, (near0,))
    d6 = torch.randn(4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(R.rot6d_to_matrix, (d6,))
    m = R.axis_angle_to_matrix(_random_aa(4, g, 2.5)).requires_grad_()
    assert torch.autograd.gradcheck(R.matrix_to_quaternion, (m,))


def test_batched_leading_dims():
    aa = torch.randn(2, 3, 4, 3, dtype=torch.float64)
    m = R.axis_angle_to_matrix(aa)
    assert m.shape == (2, 3, 4, 3, 3)
    assert torch.allclose(m.reshape(-1, 3, 3), R.axis_angle_to_matrix(aa.reshape(-1, 3)))
    assert R.matrix_to_rot6d(m).shape == (2, 3, 4, 6)


def test_slerp_ends_middle_and_the_short_way_round():
    import math

    import torch

    from diffgrasp_core.rotations import axis_angle_to_quaternion, quaternion_to_axis_angle, slerp

    q0 = axis_angle_to_quaternion(torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64))
    q1 = axis_angle_to_quaternion(torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=torch.float64))
    w = torch.tensor([[0.0], [0.5], [1.0]], dtype=torch.float64)
    aa = quaternion_to_axis_angle(slerp(q0.expand(3, 4), q1.expand(3, 4), w))
    assert torch.allclose(aa[:, 2], torch.tensor([0.0, math.pi / 4, math.pi / 2], dtype=torch.float64), atol=1e-9)
    mid_neg = quaternion_to_axis_angle(slerp(q0, -q1, torch.tensor([[0.5]], dtype=torch.float64)))  # -q1: the same rotation
    assert torch.allclose(mid_neg[0, 2], torch.tensor(math.pi / 4, dtype=torch.float64), atol=1e-9)
