"""Similarity transforms, rotation helpers and geometric layouts.

This module is the spine of the project: every state and action vector is described by a
:class:`Layout`, an ordered list of named fields whose *kind* says how a similarity transform
``g = (R, t, s)`` acts on them:

=========  ==================  ==================================================
kind       transform           examples
=========  ==================  ==================================================
point      x -> s R x + t      end-effector position, absolute position target
vector     v -> s R v          linear velocity, displacement
direction  d -> R d            rotation-matrix columns, gravity, angular velocity
scalar     unchanged           gripper opening, gripper command
=========  ==================  ==================================================

Geometric fields hold one or more 3-vectors (their size is a multiple of 3, stored xyz-contiguous).
The same layout drives the network's routing, data augmentation, OOD scene transforms, normalisation
and the equivariance tests, so that a new robot needs a new layout and no new model code.

Arrays may be numpy arrays or torch tensors with any leading shape; dtype and device are kept.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Iterable, Sequence

import numpy as np
import torch

KINDS = ("point", "vector", "direction", "scalar")
GEOMETRIC_KINDS = ("point", "vector", "direction")

ArrayLike = np.ndarray | torch.Tensor


# --------------------------------------------------------------------------------------------
# Rotation helpers (torch and numpy; inputs [..., 3] / [..., 3, 3] / [..., 6])
# --------------------------------------------------------------------------------------------


def _to_torch(x: ArrayLike) -> tuple[torch.Tensor, bool]:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.asarray(x, dtype=np.float64)), True
    return x, False


def _back(x: torch.Tensor, was_numpy: bool) -> ArrayLike:
    return x.numpy() if was_numpy else x


def rotation_about_z(theta: float) -> np.ndarray:
    """The [3, 3] rotation by ``theta`` radians about the z axis (float64)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def random_rotation(generator: np.random.Generator | None = None) -> np.ndarray:
    """A rotation drawn uniformly (Haar measure) from SO(3), as a float64 [3, 3] array."""
    rng = np.random.default_rng() if generator is None else generator
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def axis_angle_to_matrix(axis_angle: ArrayLike) -> ArrayLike:
    """Rodrigues' formula: [..., 3] axis-angle (direction = axis, norm = angle) -> [..., 3, 3]."""
    v, was_np = _to_torch(axis_angle)
    angle = v.norm(dim=-1, keepdim=True)[..., None]  # [..., 1, 1]
    k = v / angle.squeeze(-1).clamp_min(torch.finfo(v.dtype).tiny)
    zero = torch.zeros_like(k[..., 0])
    kx, ky, kz = k.unbind(-1)
    K = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], dim=-1).reshape(*k.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(K)
    R = eye + torch.sin(angle) * K + (1 - torch.cos(angle)) * (K @ K)
    return _back(R, was_np)


def matrix_to_axis_angle(matrix: ArrayLike) -> ArrayLike:
    """Inverse of :func:`axis_angle_to_matrix` for angles in [0, pi): [..., 3, 3] -> [..., 3]."""
    R, was_np = _to_torch(matrix)
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    angle = torch.acos(cos)
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(angle)
    small = sin.abs() < 1e-8
    factor = torch.where(small, torch.full_like(angle, 0.5), angle / (2 * sin.where(~small, torch.ones_like(sin))))
    return _back(w * factor[..., None], was_np)


def rotation_6d_to_matrix(d6: ArrayLike) -> ArrayLike:
    """Gram-Schmidt on two columns: [..., 6] (first column xyz, second column xyz) -> [..., 3, 3]."""
    d, was_np = _to_torch(d6)
    a1, a2 = d[..., :3], d[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return _back(torch.stack([b1, b2, b3], dim=-1), was_np)


def matrix_to_rotation_6d(matrix: ArrayLike) -> ArrayLike:
    """The first two columns of a rotation matrix: [..., 3, 3] -> [..., 6]."""
    R, was_np = _to_torch(matrix)
    return _back(torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1), was_np)


# --------------------------------------------------------------------------------------------
# Layouts
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Field:
    """One named slice of a state or action vector. Geometric kinds hold ``size // 3`` 3-vectors."""

    name: str
    kind: str
    size: int

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"field {self.name!r} has kind {self.kind!r}; the kind must be one of {KINDS}")
        if not isinstance(self.size, int) or self.size <= 0:
            raise ValueError(f"field {self.name!r} has size {self.size!r}; the size must be a positive integer")
        if self.kind in GEOMETRIC_KINDS and self.size % 3:
            raise ValueError(
                f"field {self.name!r} is a {self.kind} of size {self.size}; geometric fields hold whole "
                "3-vectors, so the size must be a multiple of 3"
            )

    @property
    def num_vectors(self) -> int:
        """Number of 3-vectors in a geometric field (0 for scalars)."""
        return self.size // 3 if self.kind in GEOMETRIC_KINDS else 0


class Layout:
    """An ordered list of :class:`Field` describing a flat state or action vector.

    Build it from fields or ``(name, kind, size)`` tuples; ``size`` may be omitted for geometric
    kinds (it defaults to 3) and for scalars (default 1)::

        Layout([("pos", "point"), ("rot", "direction", 6), ("gravity", "direction"), ("gripper", "scalar")])
    """

    def __init__(self, fields: Iterable[Field | Sequence[Any]]):
        parsed = []
        for f in fields:
            if isinstance(f, Field):
                parsed.append(f)
                continue
            if isinstance(f, dict):
                parsed.append(Field(f["name"], f["kind"], int(f["size"])))
                continue
            name, kind, *rest = f
            size = rest[0] if rest else (3 if kind in GEOMETRIC_KINDS else 1)
            parsed.append(Field(name, kind, int(size)))
        names = [f.name for f in parsed]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"layout has repeated field names {sorted(dup)}; every field needs its own name")
        if not parsed:
            raise ValueError("a layout needs at least one field")
        self.fields: tuple[Field, ...] = tuple(parsed)

    # ---- structure -----------------------------------------------------------------------
    @cached_property
    def size(self) -> int:
        """Total dimension of a vector with this layout."""
        return sum(f.size for f in self.fields)

    @cached_property
    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for f in self.fields:
            out[f.name] = slice(start, start + f.size)
            start += f.size
        return out

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(f"layout has no field {name!r}; its fields are {[f.name for f in self.fields]}")

    def vector_index(self, kinds: Sequence[str] | str) -> np.ndarray:
        """Indices of the 3-vectors of the given kinds, in layout order: an int array [n, 3]."""
        kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
        rows = []
        for f in self.fields:
            if f.kind in kinds and f.kind in GEOMETRIC_KINDS:
                start = self.slices[f.name].start
                rows.extend([start + 3 * i + j for j in range(3)] for i in range(f.num_vectors))
        return np.asarray(rows, dtype=np.int64).reshape(-1, 3)

    def vector_kinds(self, kinds: Sequence[str] = GEOMETRIC_KINDS) -> list[str]:
        """The kind of each 3-vector returned by ``vector_index(kinds)``, in the same order."""
        return [f.kind for f in self.fields if f.kind in kinds for _ in range(f.num_vectors)]

    def scalar_index(self) -> np.ndarray:
        """Indices of all scalar dimensions, in layout order: an int array [n]."""
        idx = [i for f in self.fields if f.kind == "scalar" for i in range(self.slices[f.name].start, self.slices[f.name].stop)]
        return np.asarray(idx, dtype=np.int64)

    def count(self, kind: str) -> int:
        """Number of 3-vectors (geometric kinds) or of dimensions (scalar) of a kind."""
        if kind == "scalar":
            return len(self.scalar_index())
        return sum(f.num_vectors for f in self.fields if f.kind == kind)

    def check(self, x: ArrayLike, what: str = "array") -> None:
        if x.shape[-1] != self.size:
            raise ValueError(
                f"{what} has last dimension {x.shape[-1]} but its layout {self.names()} has size {self.size}"
            )

    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    # ---- composition ----------------------------------------------------------------------
    def prefixed(self, prefix: str) -> "Layout":
        return Layout([Field(prefix + f.name, f.kind, f.size) for f in self.fields])

    @staticmethod
    def concat(*layouts: "Layout") -> "Layout":
        return Layout([f for lay in layouts for f in lay.fields])

    def repeat(self, n: int, prefix: str = "robot{i}/") -> "Layout":
        """``n`` copies of this layout, one after another, names prefixed (e.g. two arms)."""
        return Layout.concat(*(self.prefixed(prefix.format(i=i)) for i in range(n)))

    # ---- serialisation --------------------------------------------------------------------
    def to_dict(self) -> list[dict[str, Any]]:
        return [{"name": f.name, "kind": f.kind, "size": f.size} for f in self.fields]

    @classmethod
    def from_dict(cls, data: Sequence[dict[str, Any]]) -> "Layout":
        return cls(data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Layout) and self.fields == other.fields

    def __hash__(self) -> int:
        return hash(self.fields)

    def __repr__(self) -> str:
        inner = ", ".join(f"{f.name}:{f.kind}[{f.size}]" for f in self.fields)
        return f"Layout({inner})"


# --------------------------------------------------------------------------------------------
# SIM(3)
# --------------------------------------------------------------------------------------------


def _rng(generator: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(generator, np.random.Generator):
        return generator
    return np.random.default_rng(generator)


class SIM3:
    """A similarity transform x -> s R x + t (R in SO(3), s > 0), stored in float64.

    ``g.apply(layout, x)`` transforms a layout-tagged array, ``g.apply_points(pc)`` a [..., 3] cloud.
    Composition follows function composition: ``(g @ h).apply_points(x) == g.apply_points(h.apply_points(x))``.
    """

    __slots__ = ("rotation", "translation", "scale")

    def __init__(self, rotation: ArrayLike | None = None, translation: ArrayLike | None = None, scale: float = 1.0):
        R = np.eye(3) if rotation is None else np.asarray(_numpy(rotation), dtype=np.float64)
        t = np.zeros(3) if translation is None else np.asarray(_numpy(translation), dtype=np.float64).reshape(3)
        if R.shape != (3, 3):
            raise ValueError(f"rotation must be a [3, 3] matrix, got shape {R.shape}")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("rotation must be a proper rotation matrix (orthonormal, determinant +1)")
        scale = float(scale)
        if not (scale > 0 and math.isfinite(scale)):
            raise ValueError(f"scale must be a positive finite number, got {scale}")
        self.rotation, self.translation, self.scale = R, t, scale

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def identity(cls) -> "SIM3":
        return cls()

    @classmethod
    def random(
        cls,
        rotation: str = "so3",
        scale: tuple[float, float] | float = (0.5, 2.0),
        translation: float | Sequence[float] = 1.0,
        generator: np.random.Generator | int | None = None,
    ) -> "SIM3":
        """A random element.

        Args:
            rotation: ``"so3"`` (uniform over SO(3)), ``"z"`` (uniform yaw) or ``"none"``.
            scale: ``(lo, hi)`` for s ~ U(lo, hi), or a fixed number.
            translation: standard deviation of a Gaussian translation (a number or one per axis).
            generator: a numpy Generator or a seed, for reproducibility.
        """
        rng = _rng(generator)
        if rotation == "so3":
            R = random_rotation(rng)
        elif rotation == "z":
            R = rotation_about_z(rng.uniform(0, 2 * math.pi))
        elif rotation == "none":
            R = np.eye(3)
        else:
            raise ValueError(f"rotation must be 'so3', 'z' or 'none', got {rotation!r}")
        s = float(scale) if np.isscalar(scale) else float(rng.uniform(scale[0], scale[1]))
        t = rng.standard_normal(3) * np.asarray(translation, dtype=np.float64)
        return cls(R, t, s)

    # ---- group operations -----------------------------------------------------------------
    def compose(self, other: "SIM3") -> "SIM3":
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return SIM3(
            self.rotation @ other.rotation,
            self.scale * self.rotation @ other.translation + self.translation,
            self.scale * other.scale,
        )

    __matmul__ = compose

    def inverse(self) -> "SIM3":
        Rt = self.rotation.T
        return SIM3(Rt, -(Rt @ self.translation) / self.scale, 1.0 / self.scale)

    def as_matrix(self) -> np.ndarray:
        """Homogeneous [4, 4] matrix."""
        M = np.eye(4)
        M[:3, :3] = self.scale * self.rotation
        M[:3, 3] = self.translation
        return M

    # ---- actions --------------------------------------------------------------------------
    def _params(self, x: ArrayLike) -> tuple[Any, Any]:
        if isinstance(x, torch.Tensor):
            return (
                torch.as_tensor(self.rotation, dtype=x.dtype, device=x.device),
                torch.as_tensor(self.translation, dtype=x.dtype, device=x.device),
            )
        return self.rotation.astype(x.dtype, copy=False), self.translation.astype(x.dtype, copy=False)

    def apply_points(self, pc: ArrayLike) -> ArrayLike:
        """[..., 3] points -> s R p + t."""
        R, t = self._params(pc)
        return (pc @ R.T) * self.scale + t

    def apply_vectors(self, v: ArrayLike) -> ArrayLike:
        """[..., 3] vectors -> s R v."""
        R, _ = self._params(v)
        return (v @ R.T) * self.scale

    def apply_directions(self, d: ArrayLike) -> ArrayLike:
        """[..., 3] directions -> R d."""
        R, _ = self._params(d)
        return d @ R.T

    def apply(self, layout: Layout, x: ArrayLike) -> ArrayLike:
        """Transform a layout-tagged array [..., layout.size]; a new array of the same type and dtype."""
        layout.check(x, "the array to transform")
        is_torch = isinstance(x, torch.Tensor)
        out = x.clone() if is_torch else np.array(x, copy=True)
        for kind, fn in (("point", self.apply_points), ("vector", self.apply_vectors), ("direction", self.apply_directions)):
            idx = layout.vector_index(kind)
            if len(idx) == 0:
                continue
            flat = idx.reshape(-1)
            if is_torch:
                flat_t = torch.as_tensor(flat, device=x.device)
                vecs = x[..., flat_t].reshape(*x.shape[:-1], len(idx), 3)
                out[..., flat_t] = fn(vecs).reshape(*x.shape[:-1], -1)
            else:
                vecs = x[..., flat].reshape(*x.shape[:-1], len(idx), 3)
                out[..., flat] = fn(vecs).reshape(*x.shape[:-1], -1)
        return out

    def __repr__(self) -> str:
        return f"SIM3(scale={self.scale:.4g}, translation={np.round(self.translation, 4).tolist()}, rotation={np.round(self.rotation, 4).tolist()})"


def _numpy(x: ArrayLike) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
