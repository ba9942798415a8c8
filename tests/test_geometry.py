import numpy as np
import pytest
import torch

from equibot.geometry import (
    SIM3,
    Layout,
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    random_rotation,
    rotation_6d_to_matrix,
    rotation_about_z,
)

LAYOUT = Layout([("pos", "point"), ("vel", "vector"), ("rot", "direction", 6), ("grip", "scalar")])


def test_layout_structure():
    assert LAYOUT.size == 13
    assert [f.name for f in LAYOUT.fields] == ["pos", "vel", "rot", "grip"]
    assert [f.size for f in LAYOUT.fields] == [3, 3, 6, 1]
    assert LAYOUT.vector_index("direction").tolist() == [[6, 7, 8], [9, 10, 11]]
    assert LAYOUT.scalar_index().tolist() == [12]
    assert Layout.from_dict(LAYOUT.to_dict()) == LAYOUT
    two = LAYOUT.repeat(2)
    assert two.size == 26 and two.fields[4].name == "robot1/pos"


@pytest.mark.parametrize(
    "fields, message",
    [
        ([("a", "point", 4)], "multiple of 3"),
        ([("a", "spin", 3)], "kind"),
        ([("a", "point"), ("a", "scalar")], "repeated"),
        ([], "at least one"),
    ],
)
def test_layout_errors(fields, message):
    with pytest.raises(ValueError, match=message):
        Layout(fields)


def test_apply_acts_by_kind(sim3):
    x = np.random.default_rng(0).normal(size=(5, 4, LAYOUT.size))
    y = sim3.apply(LAYOUT, x)
    R, t, s = sim3.rotation, sim3.translation, sim3.scale
    np.testing.assert_allclose(y[..., 0:3], s * x[..., 0:3] @ R.T + t, atol=1e-12)
    np.testing.assert_allclose(y[..., 3:6], s * x[..., 3:6] @ R.T, atol=1e-12)
    np.testing.assert_allclose(y[..., 6:9], x[..., 6:9] @ R.T, atol=1e-12)
    np.testing.assert_allclose(y[..., 9:12], x[..., 9:12] @ R.T, atol=1e-12)
    np.testing.assert_array_equal(y[..., 12], x[..., 12])


def test_apply_keeps_type_and_dtype(sim3):
    xn = np.ones((2, LAYOUT.size), dtype=np.float32)
    assert sim3.apply(LAYOUT, xn).dtype == np.float32
    xt = torch.ones(3, 2, LAYOUT.size, dtype=torch.float64)
    out = sim3.apply(LAYOUT, xt)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64 and out.shape == xt.shape
    assert sim3.apply_points(torch.zeros(7, 3)).dtype == torch.float32


def test_group_laws(sim3):
    h = SIM3.random(generator=7)
    x = np.random.default_rng(1).normal(size=(10, 3))
    np.testing.assert_allclose((sim3 @ h).apply_points(x), sim3.apply_points(h.apply_points(x)), atol=1e-12)
    np.testing.assert_allclose(sim3.inverse().apply_points(sim3.apply_points(x)), x, atol=1e-12)
    np.testing.assert_allclose(sim3.as_matrix() @ np.r_[x[0], 1.0], np.r_[sim3.apply_points(x[0]), 1.0], atol=1e-12)


def test_random_modes():
    g = SIM3.random(rotation="z", scale=1.5, translation=0.0, generator=0)
    assert np.allclose(g.rotation[2], [0, 0, 1]) and g.scale == 1.5 and np.allclose(g.translation, 0)
    assert np.allclose(SIM3.random(rotation="none", generator=0).rotation, np.eye(3))
    with pytest.raises(ValueError, match="rotation must be"):
        SIM3.random(rotation="xy")
    with pytest.raises(ValueError, match="proper rotation"):
        SIM3(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="scale"):
        SIM3(scale=0.0)


def test_rotation_helpers():
    rng = np.random.default_rng(3)
    R = random_rotation(rng)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
    np.testing.assert_allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-12)
    aa = np.array([0.3, -0.2, 0.9])
    np.testing.assert_allclose(matrix_to_axis_angle(axis_angle_to_matrix(aa)), aa, atol=1e-10)
    np.testing.assert_allclose(axis_angle_to_matrix(np.array([0, 0, 0.7])), rotation_about_z(0.7), atol=1e-12)
    batch = torch.randn(4, 6, dtype=torch.float64)
    Rs = rotation_6d_to_matrix(batch)
    assert torch.allclose(Rs @ Rs.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(4, 3, 3), atol=1e-12)
