"""Tests for the shared OOD scene setups (equibot.envs.ood)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from equibot.envs.ood import OOD_SETUPS, SceneRandomization, SceneTransform, get_setup
from equibot.geometry import SIM3, rotation_about_z

CENTER = np.array([256.0, 256.0, 0.0])


def _samples(name: str, n: int = 400, unit: float = 512.0, seed: int = 0) -> list[SceneTransform]:
    rng = np.random.default_rng(seed)
    setup = get_setup(name)
    return [setup.sample(rng, unit, CENTER) for _ in range(n)]


def test_setup_names() -> None:
    for name in ("original", "R", "S", "S_uniform", "P", "RSP"):
        assert name in OOD_SETUPS
    assert get_setup("RSP") is OOD_SETUPS["RSP"]


def test_original_is_identity() -> None:
    for t in _samples("original", 20):
        assert t.is_identity and t.is_similarity
        p = np.random.default_rng(1).normal(size=(5, 3)) * 100
        np.testing.assert_allclose(t.apply_points(p), p, rtol=0, atol=1e-10)


def test_rotation_ranges() -> None:
    ts = _samples("R")
    yaws = np.array([t.yaw for t in ts])
    assert np.all((yaws >= 0) & (yaws < 2 * math.pi))
    assert yaws.min() < 0.3 and yaws.max() > 2 * math.pi - 0.3  # covers the whole circle
    for t in ts:
        np.testing.assert_array_equal(t.scale, np.ones(3))
        np.testing.assert_array_equal(t.offset, np.zeros(3))


def test_nonuniform_scale_ranges_and_aspect_limit() -> None:
    ts = _samples("S", 1000)
    scales = np.stack([t.scale for t in ts])
    assert scales.min() >= 1.0 and scales.max() <= 2.0
    ratio = scales.max(1) / scales.min(1)
    assert np.all(ratio <= 1.33 + 1e-12)
    assert ratio.max() > 1.25  # genuinely non-uniform
    assert not all(t.is_similarity for t in ts)
    assert all(t.yaw == 0.0 and not t.offset.any() for t in ts)
    # a loose limit lets the full range through
    loose = SceneRandomization(scale_low=1.0, scale_high=2.0, aspect_limit=100.0)
    rng = np.random.default_rng(0)
    r = np.array([(lambda s: s.max() / s.min())(loose.sample(rng).scale) for _ in range(500)])
    assert r.max() > 1.6


def test_uniform_scale_is_similarity_and_matches_sim3() -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(7, 3)) * 200 + CENTER
    for t in _samples("S_uniform", 50) + _samples("RSP_uniform", 50, seed=4):
        assert t.is_similarity
        assert 1.0 <= t.scale[0] <= 2.0 and np.all(t.scale == t.scale[0])
        g = t.as_sim3()
        assert isinstance(g, SIM3)
        np.testing.assert_allclose(t.apply_points(pts), g.apply_points(pts), rtol=1e-12, atol=1e-9)


def test_as_sim3_rejects_nonuniform_scale() -> None:
    t = SceneTransform(yaw=0.3, scale=np.array([1.0, 1.2, 1.1]))
    assert not t.is_similarity
    with pytest.raises(ValueError, match="not uniform"):
        t.as_sim3()


def test_apply_points_order_scale_then_yaw_then_offset() -> None:
    t = SceneTransform(yaw=0.7, scale=np.array([1.5, 1.2, 1.3]), offset=np.array([10.0, -20.0, 0.0]), center=CENTER)
    p = np.array([[300.0, 200.0, 0.0], [100.0, 400.0, 5.0]])
    expected = (rotation_about_z(0.7) @ ((p - CENTER) * t.scale).T).T + CENTER + t.offset
    np.testing.assert_allclose(t.apply_points(p), expected, rtol=1e-13)
    np.testing.assert_allclose(t.inverse_apply_points(t.apply_points(p)), p, rtol=1e-12, atol=1e-10)
    # rigid part and scaling part compose to the whole
    np.testing.assert_allclose(t.rigid_part().apply_points(t.scaling_part(p)), t.apply_points(p), rtol=1e-12)
    # the centre is fixed by scale and yaw, moved only by the offset
    np.testing.assert_allclose(t.apply_points(CENTER), CENTER + t.offset, atol=1e-10)


def test_position_offsets() -> None:
    ts = _samples("P", 3000, unit=512.0)
    off = np.stack([t.offset for t in ts])
    assert np.all(off[:, 2] == 0.0)
    std = off[:, :2].std(0)
    np.testing.assert_allclose(std, 0.5 * 512.0, rtol=0.08)
    assert abs(off[:, :2].mean()) < 0.1 * 256
    # the std is measured in units of position_unit
    off1 = np.stack([t.offset for t in _samples("P", 3000, unit=1.0)])
    np.testing.assert_allclose(off1, off / 512.0, rtol=1e-12)


def test_rsp_combines_components_from_independent_streams() -> None:
    # With the same parent RNG state, RSP shares its yaw with R, its scale with S, its offset with P,
    # and every setup consumes the parent generator identically.
    for seed in range(5):
        draws = {}
        for name in ("R", "S", "P", "RSP", "original"):
            rng = np.random.default_rng(seed)
            draws[name] = (get_setup(name).sample(rng, 512.0, CENTER), rng.integers(1 << 30))
        assert draws["RSP"][0].yaw == draws["R"][0].yaw
        np.testing.assert_array_equal(draws["RSP"][0].scale, draws["S"][0].scale)
        np.testing.assert_array_equal(draws["RSP"][0].offset, draws["P"][0].offset)
        assert len({d[1] for d in draws.values()}) == 1


def test_get_setup_errors_list_valid_names() -> None:
    with pytest.raises(ValueError) as e:
        get_setup("rotation")
    msg = str(e.value)
    assert "rotation" in msg
    for name in ("original", "R", "S", "S_uniform", "P", "RSP"):
        assert repr(name) in msg


def test_randomization_validation() -> None:
    with pytest.raises(ValueError, match="scale_low"):
        SceneRandomization(scale_low=2.0, scale_high=1.0)
    with pytest.raises(ValueError, match="scale_low"):
        SceneRandomization(scale_low=0.0, scale_high=1.0)
    with pytest.raises(ValueError, match="aspect_limit"):
        SceneRandomization(aspect_limit=0.5)
    with pytest.raises(ValueError, match="position_std"):
        SceneRandomization(position_std=-1.0)
    with pytest.raises(ValueError, match="positive"):
        SceneTransform(scale=np.array([1.0, -1.0, 1.0]))
    with pytest.raises(TypeError):
        OOD_SETUPS["R"].sample(np.random.RandomState(0))  # type: ignore[arg-type]


def test_every_list_of_setups_comes_from_envs_ood():
    """The command line, the reports and the task specs use this module's lists, not their own."""
    from equibot.cli import SETUP_CHOICES, build_parser
    from equibot.envs.ood import PAPER_SETUPS, SETUP_LABELS, SIMILARITY_SETUPS
    from equibot.evaluation import report
    from equibot.tasks import get_task, task_names

    assert PAPER_SETUPS == ("original", "R", "S", "P", "RSP")
    assert set(PAPER_SETUPS) <= set(OOD_SETUPS) and set(SETUP_LABELS) == set(OOD_SETUPS)
    assert SETUP_CHOICES == list(OOD_SETUPS)
    parser = build_parser()
    assert parser.parse_args(["eval", "--run", "r"]).setups == list(PAPER_SETUPS)
    # report resolves its default when it runs: PAPER_SETUPS for --runs, the records' own setups for --records
    assert parser.parse_args(["report", "--runs", "r", "--out", "o"]).setups is None
    assert report.SETUP_ORDER == list(PAPER_SETUPS) and report.SETUP_NAMES == SETUP_LABELS
    assert SIMILARITY_SETUPS == tuple(n for n, s in OOD_SETUPS.items() if s.is_similarity)
    for name in task_names():
        assert set(get_task(name).setups) <= set(OOD_SETUPS)
    assert get_task("pusht").setups == tuple(OOD_SETUPS) and get_task("can").setups == SIMILARITY_SETUPS


def test_setup_names_import_without_torch():
    """The command line's choices come from here, and its --help must not wait for torch."""
    import subprocess
    import sys

    code = "import sys, equibot.envs.ood; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"
