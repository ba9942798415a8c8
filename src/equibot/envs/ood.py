"""One definition of the paper's out-of-distribution (OOD) scene setups, shared by every task.

A :class:`SceneRandomization` says *how* a scene may be transformed (rotation, per-axis or uniform
scale with an aspect limit, Gaussian position offset); :meth:`SceneRandomization.sample` draws one
:class:`SceneTransform` from a numpy Generator. The setups are the paper's (Sec. 4.1, "Evaluation
setups": rotation about the z axis, a scale of 1x to 2x with up to a 1.33 aspect-ratio change, a
large position offset, and all three combined), with these distributions:

- rotation: a yaw ``θ ~ U(0, 2π)`` about the vertical z axis through the scene centre;
- scale: three values ``U(scale_low, scale_high)`` (one per axis x, y, z of the scene's canonical
  frame), redrawn until ``max / min <= aspect_limit`` (non-uniform, the paper's "S"), or a single
  ``U(scale_low, scale_high)`` for all axes (``uniform_scale=True``);
- position: an offset ``N(0, (position_std · position_unit)²)`` on x and y (z offset is 0), where
  ``position_unit`` is the task's workspace size (1 m scenes in the reference, 512 px for Push T).

A transform maps canonical scene coordinates to world coordinates by, in this order, scaling per
axis about the scene centre ``c`` (in the scene's canonical axes), rotating by the yaw about the
vertical axis through ``c``, and adding the offset::

    world = c + offset + Rz(yaw) · diag(scale) · (canonical - c)

The scene centre ``c`` is the world origin unless the task says otherwise (Push T uses the workspace
centre (256, 256, 0)). For uniform scale the transform is a similarity, available as a
:class:`~equibot.geometry.SIM3` through :meth:`SceneTransform.as_sim3`.

Each component is drawn from its own sub-stream spawned from exactly one draw of the caller's
Generator, so (a) every setup consumes the parent Generator identically (environments with
different setups stay in step across resets) and (b) with the same parent state, ``"R"`` and
``"RSP"`` get the same yaw, ``"S"`` and ``"RSP"`` the same scales, ``"P"`` and ``"RSP"`` the same
offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # equibot.geometry imports torch; the setup names must not (the CLI's --help uses them)
    from equibot.geometry import SIM3

__all__ = [
    "SceneRandomization",
    "SceneTransform",
    "OOD_SETUPS",
    "PAPER_SETUPS",
    "SIMILARITY_SETUPS",
    "SETUP_LABELS",
    "DEFAULT_POSITION_STD",
    "get_setup",
    "resolve_scene",
]

#: Standard deviation of the "P" offset, in units of the task's workspace size (the reference uses
#: 0.5 m on scenes about 1 m across).
DEFAULT_POSITION_STD = 0.5

_MAX_SCALE_TRIES = 100_000


def _vec3(x: object, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must hold 3 numbers (x, y, z), got shape {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


@dataclass(frozen=True, eq=False)
class SceneTransform:
    """One sampled scene transform: canonical scene coordinates -> world coordinates.

    Attributes:
        yaw: rotation about the vertical (z) axis through ``center``, in radians.
        scale: float64 [3], per-axis scale in the scene's canonical axes (equal entries when uniform).
        offset: float64 [3], world translation added last (z = 0 for the OOD setups).
        center: float64 [3], the scene centre about which scale and yaw act (default: world origin).
    """

    yaw: float = 0.0
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        yaw = float(self.yaw)
        if not math.isfinite(yaw):
            raise ValueError(f"yaw must be finite, got {self.yaw}")
        scale = _vec3(self.scale, "scale")
        if np.any(scale <= 0):
            raise ValueError(f"scale must be positive on every axis, got {scale.tolist()}")
        object.__setattr__(self, "yaw", yaw)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "offset", _vec3(self.offset, "offset"))
        object.__setattr__(self, "center", _vec3(self.center, "center"))
        for name in ("scale", "offset", "center"):
            getattr(self, name).setflags(write=False)

    @classmethod
    def identity(cls, center: object = (0.0, 0.0, 0.0)) -> "SceneTransform":
        """The transform that leaves the scene canonical."""
        return cls(center=np.asarray(center, dtype=np.float64))

    # ---- properties -----------------------------------------------------------------------
    @property
    def rotation(self) -> np.ndarray:
        """The [3, 3] yaw rotation (float64)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def is_similarity(self) -> bool:
        """True when the scale is uniform (all three entries equal to within 1e-12 relative)."""
        return bool(np.all(np.abs(self.scale - self.scale[0]) <= 1e-12 * self.scale[0]))

    @property
    def is_identity(self) -> bool:
        return bool(
            math.isclose(math.remainder(self.yaw, 2 * math.pi), 0.0, abs_tol=1e-15)
            and np.all(self.scale == 1.0)
            and np.all(self.offset == 0.0)
        )

    @property
    def mean_scale(self) -> float:
        """Geometric mean of the x and y scales: how 2-D lengths (radii, widths) grow on average."""
        return float(math.sqrt(self.scale[0] * self.scale[1]))

    # ---- as group elements ------------------------------------------------------------------
    def as_sim3(self) -> SIM3:
        """The transform as a similarity ``x -> s R x + t``; only for uniform scale."""
        if not self.is_similarity:
            raise ValueError(
                f"scene scale {self.scale.tolist()} is not uniform, so this scene transform is not a "
                "similarity and has no SIM3 form; use apply_points() for positions, or sample from a "
                "setup with uniform_scale=True (e.g. 'S_uniform')"
            )
        from equibot.geometry import SIM3

        s = float(self.scale[0])
        R = self.rotation
        return SIM3(R, self.center + self.offset - s * (R @ self.center), s)

    def rigid_part(self) -> SIM3:
        """Yaw about ``center`` followed by the offset (no scale): ``x -> c + o + R (x - c)``."""
        from equibot.geometry import SIM3

        R = self.rotation
        return SIM3(R, self.center + self.offset - R @ self.center, 1.0)

    def scaling_part(self, p: np.ndarray) -> np.ndarray:
        """Only the per-axis scale about ``center``: ``c + diag(scale) (p - c)``; [..., 3] -> [..., 3]."""
        p = np.asarray(p, dtype=np.float64)
        return self.center + (p - self.center) * self.scale

    # ---- actions on arrays ------------------------------------------------------------------
    def apply_points(self, p: np.ndarray) -> np.ndarray:
        """Canonical -> world for [..., 3] points: scale per axis, then yaw, then offset (float64).

        For uniform scale this equals ``self.as_sim3().apply_points(p)``.
        """
        p = np.asarray(p, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points must have shape [..., 3], got {p.shape}")
        q = (p - self.center) * self.scale
        return q @ self.rotation.T + self.center + self.offset

    def inverse_apply_points(self, p: np.ndarray) -> np.ndarray:
        """World -> canonical for [..., 3] points: the inverse of :meth:`apply_points` (float64)."""
        p = np.asarray(p, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points must have shape [..., 3], got {p.shape}")
        q = (p - self.center - self.offset) @ self.rotation
        return q / self.scale + self.center

    def __repr__(self) -> str:
        return (
            f"SceneTransform(yaw={self.yaw:.4f}, scale={np.round(self.scale, 4).tolist()}, "
            f"offset={np.round(self.offset, 4).tolist()}, center={np.round(self.center, 4).tolist()})"
        )


@dataclass(frozen=True)
class SceneRandomization:
    """How a scene may be transformed at reset (the paper's OOD axes R, S and P).

    Attributes:
        rotation: draw a yaw ``U(0, 2π)`` about the vertical axis through the scene centre.
        scale_low, scale_high: bounds of the scale distribution ``U(scale_low, scale_high)``.
        aspect_limit: non-uniform scales are redrawn until ``max / min <= aspect_limit`` (over x, y, z).
        uniform_scale: one scale for all three axes instead of one per axis.
        position_std: standard deviation of the x, y offset, in units of ``position_unit``
            (the task's workspace size).
    """

    rotation: bool = False
    scale_low: float = 1.0
    scale_high: float = 1.0
    aspect_limit: float = 1.33
    uniform_scale: bool = False
    position_std: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = float(self.scale_low), float(self.scale_high)
        if not (0 < lo <= hi < math.inf):
            raise ValueError(f"need 0 < scale_low <= scale_high < inf, got scale_low={lo}, scale_high={hi}")
        if not (self.aspect_limit >= 1.0):
            raise ValueError(f"aspect_limit must be >= 1 (a ratio max/min), got {self.aspect_limit}")
        if not self.uniform_scale and lo < hi and self.aspect_limit == 1.0:
            raise ValueError(
                "aspect_limit=1 with scale_low < scale_high can never be met by independent per-axis "
                "draws; use uniform_scale=True for equal scales"
            )
        if not (self.position_std >= 0 and math.isfinite(self.position_std)):
            raise ValueError(f"position_std must be a finite number >= 0, got {self.position_std}")

    @property
    def randomizes_scale(self) -> bool:
        return self.scale_low != 1.0 or self.scale_high != 1.0

    @property
    def is_similarity(self) -> bool:
        """True when every transform this randomisation can draw is a similarity."""
        return self.uniform_scale or self.scale_low == self.scale_high

    def sample(
        self,
        rng: np.random.Generator,
        position_unit: float = 1.0,
        center: object = (0.0, 0.0, 0.0),
    ) -> SceneTransform:
        """Draw one :class:`SceneTransform`.

        Args:
            rng: the caller's Generator (the environment's RNG); exactly one draw is taken from it.
            position_unit: the task's workspace size; the offset std is ``position_std * position_unit``.
            center: the scene centre (world coordinates, [3]) about which scale and yaw act.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if not (position_unit > 0 and math.isfinite(position_unit)):
            raise ValueError(f"position_unit must be a positive finite number, got {position_unit}")
        seeds = rng.integers(0, 2**63 - 1, size=3)
        rot_rng, scale_rng, pos_rng = (np.random.default_rng(int(s)) for s in seeds)

        yaw = float(rot_rng.uniform(0.0, 2 * math.pi)) if self.rotation else 0.0

        lo, hi = float(self.scale_low), float(self.scale_high)
        if lo == hi:
            scale = np.full(3, lo)
        elif self.uniform_scale:
            scale = np.full(3, float(scale_rng.uniform(lo, hi)))
        else:
            for _ in range(_MAX_SCALE_TRIES):
                scale = scale_rng.uniform(lo, hi, size=3)
                if scale.max() / scale.min() <= self.aspect_limit:
                    break
            else:  # pragma: no cover - only for pathological limits
                raise RuntimeError(
                    f"could not draw scales in [{lo}, {hi}] with aspect <= {self.aspect_limit} in "
                    f"{_MAX_SCALE_TRIES} tries; raise aspect_limit"
                )

        offset = np.zeros(3)
        if self.position_std > 0:
            offset[:2] = pos_rng.normal(0.0, self.position_std * position_unit, size=2)
        return SceneTransform(yaw=yaw, scale=scale, offset=offset, center=np.asarray(center, dtype=np.float64))


#: Every OOD setup, by name: the paper's five (``PAPER_SETUPS``; "S" is its non-uniform scale) and
#: the similarity-only variants "S_uniform" and "RSP_uniform", for exact equivariance checks.
OOD_SETUPS: dict[str, SceneRandomization] = {
    "original": SceneRandomization(),
    "R": SceneRandomization(rotation=True),
    "S": SceneRandomization(scale_low=1.0, scale_high=2.0, aspect_limit=1.33),
    "S_uniform": SceneRandomization(scale_low=1.0, scale_high=2.0, uniform_scale=True),
    "P": SceneRandomization(position_std=DEFAULT_POSITION_STD),
    "RSP": SceneRandomization(
        rotation=True, scale_low=1.0, scale_high=2.0, aspect_limit=1.33, position_std=DEFAULT_POSITION_STD
    ),
    "RSP_uniform": SceneRandomization(
        rotation=True, scale_low=1.0, scale_high=2.0, uniform_scale=True, position_std=DEFAULT_POSITION_STD
    ),
}

#: The paper's five setups, in its order: the default of evaluation, reports and experiment scripts.
PAPER_SETUPS: tuple[str, ...] = ("original", "R", "S", "P", "RSP")

#: The setups whose every transform is a similarity (rigid motion and uniform scale): what a task
#: that can only move or rescale its whole scene (Robomimic) supports.
SIMILARITY_SETUPS: tuple[str, ...] = tuple(name for name, setup in OOD_SETUPS.items() if setup.is_similarity)

#: How tables and figures name the setups.
SETUP_LABELS: dict[str, str] = {
    "original": "Original",
    "R": "R",
    "S": "S",
    "P": "P",
    "RSP": "R+S+P",
    "S_uniform": "S (uniform)",
    "RSP_uniform": "R+S+P (uniform)",
}


def get_setup(name: str) -> SceneRandomization:
    """The :class:`SceneRandomization` of a named OOD setup (see :data:`OOD_SETUPS`)."""
    if isinstance(name, SceneRandomization):
        return name
    try:
        return OOD_SETUPS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown OOD setup {name!r}; valid setups are {list(OOD_SETUPS)}"
        ) from None


def resolve_scene(scene: "SceneRandomization | str | None") -> "SceneRandomization | None":
    """An environment's ``scene`` argument as a :class:`SceneRandomization` (None: canonical scenes).

    Accepts a setup name of :data:`OOD_SETUPS`, a :class:`SceneRandomization` or None; anything
    else raises a TypeError, an unknown name a ValueError listing the setups.
    """
    if isinstance(scene, str):
        scene = get_setup(scene)
    if scene is not None and not isinstance(scene, SceneRandomization):
        raise TypeError(f"scene must be a SceneRandomization, a setup name or None, got {type(scene).__name__}")
    return scene
