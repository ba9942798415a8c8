"""Normalisation statistics, computed over the whole training set and stored in checkpoints.

A :class:`Normalizer` is a per-dimension affine map ``x_n = (x - offset) / scale``. Both policies use
it, with statistics chosen so that they respect the geometry of the layouts:

* Diffusion Policy (:func:`fit_diffusion_policy`): every dimension is mapped to [-1, 1] from its
  min and max (:func:`fit_minmax`); what a *constant* dimension gets is set by ``constant_scale``
  (below).
* EquiBot (:func:`fit_equibot`): points and vectors are left to the encoder's canonicalisation
  (centroid and mean radius of the cloud) plus one joint isotropic scale ``target_norm`` =
  (mean point-cloud radius) / (action scale), as the paper's supplementary describes; direction
  fields get one isotropic scale per field (their largest norm; 1 for unit vectors); scalars are
  mapped to [-1, 1] per dimension. Nothing here may mix x, y and z, or equivariance would break.

A dimension that is constant in the data (gravity, a gripper that never moves, Push T's goal) gets
offset equal to its value and a finite scale, so that a different test-time value moves the input by
a bounded amount instead of blowing it up by 1e12 (the reference divides by max - min + 1e-12).
Which scale (:data:`CONSTANT_SCALES`, Diffusion Policy's ``constant_scale`` setting):

* ``"unit"``: scale 1 in raw units. A constant position in pixels then moves the normalised input
  by hundreds when the scene moves, while the varying positions beside it move by about one.
* ``"layout"``: the scale follows the field's kind in the layout, so that a moved constant point
  moves the normalised input about as much as a moved varying point does:

  - point (and the cloud's axes): the *shared point range* R_p, the largest half-range
    (max − min)/2 over all non-constant coordinates of the cloud and of every point field of the
    state and the action;
  - vector: the largest half-range over the non-constant coordinates of the vector fields (state
    and action), R_p if there are none;
  - direction and scalar: 1 (directions are unit-sized; a scalar has no shared unit).

  Where nothing varies, R_p = 1. EquiBot's statistics (:func:`fit_equibot`) are not affected: its
  scalars keep scale 1 when constant.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..geometry import Layout

# Below this range (relative to the magnitude) a dimension is treated as constant.
CONSTANT_RTOL = 1e-6

# How Diffusion Policy's min-max normaliser scales a dimension that is constant in the data.
CONSTANT_SCALES = ("unit", "layout")


@dataclass
class Normalizer:
    """Per-dimension affine normalisation; ``offset`` and ``scale`` are float64 arrays [D]."""

    offset: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        self.offset = np.asarray(self.offset, dtype=np.float64).reshape(-1)
        self.scale = np.asarray(self.scale, dtype=np.float64).reshape(-1)
        if self.offset.shape != self.scale.shape:
            raise ValueError(f"normaliser offset has {self.offset.size} dims but scale has {self.scale.size}")
        if not (np.all(np.isfinite(self.scale)) and np.all(self.scale > 0) and np.all(np.isfinite(self.offset))):
            raise ValueError("normaliser scales must be positive and finite, offsets finite")

    @classmethod
    def identity(cls, dim: int) -> "Normalizer":
        return cls(np.zeros(dim), np.ones(dim))

    @property
    def dim(self) -> int:
        return self.offset.size

    def _params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.as_tensor(self.offset, dtype=x.dtype, device=x.device),
            torch.as_tensor(self.scale, dtype=x.dtype, device=x.device),
        )

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        offset, scale = self._params(x)
        return (x - offset) / scale

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        offset, scale = self._params(x)
        return x * scale + offset

    def to_dict(self) -> dict[str, Any]:
        return {"offset": self.offset.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Normalizer":
        return cls(data["offset"], data["scale"])


def _flat(x: np.ndarray, dim: int) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64).reshape(-1, dim)
    if x.shape[0] == 0:
        raise ValueError("cannot compute normalisation statistics from an empty training set")
    if not np.all(np.isfinite(x)):
        raise ValueError("training data contains NaN or inf; clean the dataset before computing statistics")
    return x


def _is_constant(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Which dims of a [lo, hi] range count as constant (range below CONSTANT_RTOL of the magnitude)."""
    return (hi - lo) / 2 <= CONSTANT_RTOL * np.maximum(1.0, np.abs((hi + lo) / 2))


def _minmax_params(lo: np.ndarray, hi: np.ndarray, constant_scale: np.ndarray | float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Offset/scale mapping [lo, hi] to [-1, 1]; constant dims get offset = value and scale
    ``constant_scale`` (a number or one per dim)."""
    offset = (hi + lo) / 2
    half = (hi - lo) / 2
    return offset, np.where(_is_constant(lo, hi), constant_scale, half)


def fit_minmax(x: np.ndarray, dim: int, constant_scale: np.ndarray | float = 1.0) -> Normalizer:
    """Per-dimension min-max normaliser to [-1, 1] over all rows of ``x`` [..., dim]; a constant
    dimension gets scale ``constant_scale`` (a positive number or an array [dim])."""
    x = _flat(x, dim)
    return Normalizer(*_minmax_params(x.min(0), x.max(0), constant_scale))


def fit_diffusion_policy(
    pc: np.ndarray, state: np.ndarray, action: np.ndarray, state_layout: Layout, action_layout: Layout,
    constant_scale: str = "layout",
) -> dict[str, Normalizer]:
    """Diffusion Policy's min-max statistics over the whole training set.

    Args:
        pc: [T, N, 3] clouds (world frame); state: [T, S] by ``state_layout``; action: [T, A] by
            ``action_layout``.
        constant_scale: ``"unit"`` or ``"layout"``, the scale of constant dimensions (see the module
            docstring); varying dimensions are the same under both.

    Returns ``{"pc": Normalizer(3), "state": Normalizer(S), "action": Normalizer(A)}``.
    """
    if constant_scale not in CONSTANT_SCALES:
        raise ValueError(f"constant_scale must be one of {CONSTANT_SCALES}, got {constant_scale!r}")
    pc, state, action = _flat(pc, 3), _flat(state, state_layout.size), _flat(action, action_layout.size)
    if constant_scale == "unit":
        return {"pc": fit_minmax(pc, 3), "state": fit_minmax(state, state_layout.size), "action": fit_minmax(action, action_layout.size)}
    ranges = {k: (x.min(0), x.max(0)) for k, x in (("pc", pc), ("state", state), ("action", action))}

    def varying_half_ranges(key: str, dims: np.ndarray) -> np.ndarray:
        lo, hi = ranges[key][0][dims], ranges[key][1][dims]
        return ((hi - lo) / 2)[~_is_constant(lo, hi)]

    layouts = {"state": state_layout, "action": action_layout}
    points = [varying_half_ranges("pc", np.arange(3))]
    vectors = []
    for key, layout in layouts.items():
        points.append(varying_half_ranges(key, layout.vector_index("point").reshape(-1)))
        vectors.append(varying_half_ranges(key, layout.vector_index("vector").reshape(-1)))
    points, vectors = np.concatenate(points), np.concatenate(vectors)
    r_point = float(points.max()) if points.size else 1.0
    r_vector = float(vectors.max()) if vectors.size else r_point
    out = {"pc": Normalizer(*_minmax_params(*ranges["pc"], r_point))}
    for key, layout in layouts.items():
        fill = np.ones(layout.size)
        fill[layout.vector_index("point").reshape(-1)] = r_point
        fill[layout.vector_index("vector").reshape(-1)] = r_vector
        out[key] = Normalizer(*_minmax_params(*ranges[key], fill))
    return out


def fit_equibot(
    pc: np.ndarray, state: np.ndarray, action: np.ndarray, state_layout: Layout, action_layout: Layout, action_scale_stat: str = "max",
    centred: bool = True, scaled: bool = True,
) -> dict[str, Any]:
    """EquiBot statistics over the whole training set.

    Args:
        pc: [T, N, 3] clouds of every training frame (world frame).
        state: [T, S] states laid out by ``state_layout``; action: [T, A] by ``action_layout``.
        action_scale_stat: ``"max"`` (default) uses the largest action-vector norm, so canonical actions
            lie in the unit ball that clipping assumes *for a frame whose cloud has the mean radius*;
            ``"mean"`` uses the mean norm (the paper's wording). The canonical frame divides by each
            frame's own radius, so frames with a smaller cloud than the mean have canonical actions
            beyond the unit ball: 27 % of the frames of the scripted Can demonstrations (up to norm
            1.8) and 17 % of Square's (up to 3.4). Sampling with ``per_vector_norm`` clipping at 1
            pulls those back; on an undertrained Can policy this still predicted the demonstrations
            better than clipping at 2 or not clipping (experiments/robomimic/diagnostics/README.md).
        centred: point actions are measured from their frame's cloud centroid (True, EquiBot's
            canonical frame) or from the world origin (False: the ``no_trans`` ablation, whose
            canonical frame is not centred).
        scaled: False for the ``no_scale`` ablation, whose canonical frame divides every cloud by
            one constant: the result then also holds ``fixed_scale`` = (mean cloud radius) /
            ``target_norm``, so that training clouds reach the backbone with EquiBot's mean radius.

    Returns a dict with ``target_norm`` (float), ``max_action_norm`` (float: the canonical norm of
    the largest training action in a frame of mean cloud radius, i.e. largest norm / the
    ``action_scale_stat`` norm; 1 under ``"max"``, the clip radius that keeps every demonstrated
    action reachable) and ``state`` / ``action`` :class:`Normalizer` (and ``fixed_scale`` if not
    ``scaled``).
    """
    pc = np.asarray(pc, dtype=np.float64)
    if pc.ndim != 3 or pc.shape[-1] != 3 or pc.shape[1] == 0:
        raise ValueError(f"pc must be [T, N, 3] with N > 0, got shape {pc.shape}")
    if not np.all(np.isfinite(pc)):
        raise ValueError("training point clouds contain NaN or inf; clean the dataset first")
    state = _flat(state, state_layout.size)
    action = _flat(action, action_layout.size)
    centroid = pc.mean(axis=1)  # [T, 3]
    s_pc = float(np.linalg.norm(pc - centroid[:, None], axis=-1).mean())

    norms = []
    for kind in ("point", "vector"):
        idx = action_layout.vector_index(kind)
        if len(idx):
            vecs = action[:, idx]  # [T, n, 3]
            if kind == "point" and centred:
                if len(action) != len(centroid):
                    raise ValueError("point actions need one cloud per action row to measure their scale")
                vecs = vecs - centroid[:, None]
            norms.append(np.linalg.norm(vecs, axis=-1).reshape(-1))
    if norms:
        allnorms = np.concatenate(norms)
        s_max = float(allnorms.max())
        s_ac = s_max if action_scale_stat == "max" else float(allnorms.mean())
    else:
        s_max = s_ac = 0.0
    if s_pc <= 0:
        raise ValueError("every training point cloud is a single repeated point (mean radius 0); EquiBot needs spread-out clouds")
    # No scaled actions (or all zero): keep the canonical cloud at unit radius.
    target_norm = s_pc / s_ac if s_ac > 0 else 1.0

    out = {
        "target_norm": target_norm,
        "max_action_norm": s_max / s_ac if s_ac > 0 else 1.0,
        "state": _fit_layout_normalizer(state, state_layout),
        "action": _fit_layout_normalizer(action, action_layout),
    }
    if not scaled:
        out["fixed_scale"] = s_pc / target_norm
    return out


def _fit_layout_normalizer(x: np.ndarray, layout: Layout) -> Normalizer:
    """Identity on points/vectors, isotropic per direction field, min-max on scalars."""
    offset, scale = np.zeros(layout.size), np.ones(layout.size)
    for f in layout.fields:
        sl = layout.slices[f.name]
        if f.kind == "direction":
            m = float(np.linalg.norm(x[:, sl].reshape(len(x), -1, 3), axis=-1).max())
            scale[sl] = m if m > CONSTANT_RTOL else 1.0
        elif f.kind == "scalar":
            offset[sl], scale[sl] = _minmax_params(x[:, sl].min(0), x[:, sl].max(0))
    return Normalizer(offset, scale)


def check_equivariant_normalizer(norm: Normalizer, layout: Layout, what: str) -> None:
    """Raise if a normaliser would break equivariance of a layout (offsets on geometric dims, or
    different scales for the x, y and z of one vector)."""
    for kind in ("point", "vector", "direction"):
        for row in layout.vector_index(kind):
            if np.any(norm.offset[row] != 0) or np.ptp(norm.scale[row]) > 0:
                raise ValueError(
                    f"{what} normaliser is not isotropic on the {kind} dims {row.tolist()}: EquiBot needs offset 0 "
                    "and one scale per 3-vector"
                )
            if kind in ("point", "vector") and np.any(norm.scale[row] != 1):
                raise ValueError(
                    f"{what} normaliser scales the {kind} dims {row.tolist()}; points and vectors are scaled by the "
                    "encoder's canonicalisation (target_norm), so their normaliser scale must be 1"
                )
