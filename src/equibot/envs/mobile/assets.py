"""Generated simulation assets for the mobile bimanual tasks: a cloth grid mesh (OBJ) and a box with
three revolute flaps (URDF).

Files are written once per distinct geometry into a cache folder (``$EQUIBOT_CACHE/mobile`` or
``~/.cache/equibot/mobile``), named by a hash of their content, and written atomically (temp file +
``os.replace``) so that parallel demonstration processes can share the cache safely. Nothing is ever
written into the installed package.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from ...io import atomic_write_text

__all__ = ["cache_dir", "cloth_grid_obj", "flap_box_urdf", "FLAP_NAMES"]

#: The box's flap joints, in the order of the box's joint indices 0, 1, 2.
FLAP_NAMES = ("left", "right", "back")


def cache_dir() -> Path:
    """The folder that holds generated meshes and URDFs (created on first use)."""
    root = os.environ.get("EQUIBOT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "equibot")
    path = Path(root) / "mobile"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _write_cached(text: str, stem: str, suffix: str) -> str:
    digest = hashlib.sha1(text.encode()).hexdigest()[:16]
    path = cache_dir() / f"{stem}-{digest}{suffix}"
    if not path.exists():
        atomic_write_text(path, text)
    return str(path)


def cloth_grid_obj(size_x: float, size_y: float, n: int) -> str:
    """Path of a flat square-grid cloth mesh, ``n × n`` vertices over ``size_x × size_y`` metres,
    centred on the origin in the z = 0 plane.

    Vertex ``j * n + i`` (0-based) lies at ``x = -size_x/2 + i·size_x/(n-1)``,
    ``y = -size_y/2 + j·size_y/(n-1)``; PyBullet keeps this order in the soft body's nodes, so the
    four corners are nodes ``0`` (-x, -y), ``n-1`` (+x, -y), ``n(n-1)`` (-x, +y) and ``n²-1`` (+x, +y).
    """
    if n < 2:
        raise ValueError(f"a cloth grid needs at least 2 vertices per side, got n={n}")
    xs = np.linspace(-size_x / 2, size_x / 2, n)
    ys = np.linspace(-size_y / 2, size_y / 2, n)
    lines = [f"# cloth grid {size_x:.6f} x {size_y:.6f} m, {n} x {n} vertices"]
    lines += [f"v {x:.6f} {y:.6f} 0" for y in ys for x in xs]
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i + 1  # OBJ indices are 1-based
            b, c, d = a + 1, a + n, a + n + 1
            lines += [f"f {a} {b} {d}", f"f {a} {d} {c}"]
    return _write_cached("\n".join(lines) + "\n", "cloth", ".obj")


def _box(name: str, size: tuple[float, float, float], xyz: tuple[float, float, float], rgba: str) -> str:
    s = " ".join(f"{v:.6f}" for v in size)
    o = " ".join(f"{v:.6f}" for v in xyz)
    return (
        f'<visual name="{name}"><origin xyz="{o}"/><geometry><box size="{s}"/></geometry>'
        f'<material name="m_{name}"><color rgba="{rgba}"/></material></visual>'
        f'<collision name="{name}"><origin xyz="{o}"/><geometry><box size="{s}"/></geometry></collision>'
    )


def flap_box_urdf(length: float, width: float, height: float, wall: float = 0.005, flap_mass: float = 0.02) -> str:
    """Path of a URDF box, open at the top, with three flaps hinged on its top edges.

    Frame: the box's base link origin is the centre of its bottom face; ``length`` runs along x,
    ``width`` along y, ``height`` along z (metres). Flaps, in joint order 0, 1, 2 (:data:`FLAP_NAMES`):

    - ``left``: hinged at ``x = -length/2``, ``length/2`` long (it covers the left half of the top);
    - ``right``: hinged at ``x = +length/2``, ``length/2`` long;
    - ``back``: hinged at ``y = +width/2``, ``width`` long (it covers the whole top).

    Each flap joint is revolute with limits [0, π]: 0 is fully open (the flap lies horizontally
    outward from its hinge), π/2 upright, π closed (horizontal over the opening). The front
    (-y) side has no flap. Flaps do not collide with each other or the box (PyBullet disables
    collisions inside one multibody by default), so any closing order reaches π.
    """
    L, W, H, t = float(length), float(width), float(height), float(wall)
    brown = "0.72 0.55 0.36 1"
    flap = "0.80 0.62 0.40 1"
    walls = "".join(
        [
            _box("bottom", (L, W, t), (0, 0, t / 2), brown),
            _box("wall_left", (t, W, H), (-L / 2 + t / 2, 0, H / 2), brown),
            _box("wall_right", (t, W, H), (L / 2 - t / 2, 0, H / 2), brown),
            _box("wall_front", (L, t, H), (0, -W / 2 + t / 2, H / 2), brown),
            _box("wall_back", (L, t, H), (0, W / 2 - t / 2, H / 2), brown),
        ]
    )

    def inertial(m: float, at: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> str:
        # a small diagonal inertia; the exact value hardly matters for a quasi-statically pushed flap
        i = m * 1e-3
        o = " ".join(f"{v:.6f}" for v in at)
        return (
            f'<inertial><origin xyz="{o}"/><mass value="{m}"/>'
            f'<inertia ixx="{i}" iyy="{i}" izz="{i}" ixy="0" ixz="0" iyz="0"/></inertial>'
        )

    # A flap's link frame sits on its hinge; at q = 0 its plate extends outward and lies just below
    # the hinge (offset -t/2), so that when closed (q = π) it lies just above the box's rim.
    flaps = [
        ("left", (-L / 2, 0, H), "0 1 0", (L / 2, W, t), (-L / 4, 0, -t / 2)),
        ("right", (L / 2, 0, H), "0 -1 0", (L / 2, W, t), (L / 4, 0, -t / 2)),
        ("back", (0, W / 2, H), "1 0 0", (L, W, t), (0, W / 2, -t / 2)),
    ]
    links, joints = [], []
    for name, hinge, axis, size, centre in flaps:
        links.append(f'<link name="flap_{name}">{inertial(flap_mass, centre)}{_box(name, size, centre, flap)}</link>')
        joints.append(
            f'<joint name="hinge_{name}" type="revolute"><parent link="base"/><child link="flap_{name}"/>'
            f'<origin xyz="{hinge[0]:.6f} {hinge[1]:.6f} {hinge[2]:.6f}"/><axis xyz="{axis}"/>'
            f'<limit lower="0" upper="{np.pi:.6f}" effort="0" velocity="10"/><dynamics damping="0" friction="0"/></joint>'
        )
    text = (
        '<?xml version="1.0"?>\n<robot name="flap_box">'
        f'<link name="base">{inertial(1.0)}{walls}</link>' + "".join(links) + "".join(joints) + "</robot>\n"
    )
    return _write_cached(text, "flap_box", ".urdf")
