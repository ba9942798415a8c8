"""Standard layouts for the robots of the paper.

Per end-effector (paper supplementary, "Observation and action spaces"):

* state, 13-d: position (point), two columns of the end-effector rotation matrix (directions),
  gravity direction (direction), gripper opening (scalar);
* action, 7-d: gripper command (scalar), end-effector linear velocity (vector), angular velocity in
  axis-angle form (direction kind: it rotates with the scene but does not scale with it).

A robot with E end-effectors repeats these E times with ``robot{i}/`` prefixes.
"""

from __future__ import annotations

from .geometry import Layout

EEF_STATE = Layout(
    [
        ("eef_pos", "point", 3),
        ("eef_rot_x", "direction", 3),
        ("eef_rot_z", "direction", 3),
        ("gravity", "direction", 3),
        ("gripper", "scalar", 1),
    ]
)

EEF_VELOCITY_ACTION = Layout(
    [
        ("gripper", "scalar", 1),
        ("lin_vel", "vector", 3),
        ("ang_vel", "direction", 3),
    ]
)


def eef_state_layout(num_eef: int = 1) -> Layout:
    """The 13-d proprioception per end-effector, repeated for ``num_eef`` end-effectors."""
    return EEF_STATE.repeat(num_eef) if num_eef > 1 else EEF_STATE


def eef_velocity_action_layout(num_eef: int = 1) -> Layout:
    """The 7-d velocity + gripper action per end-effector, repeated for ``num_eef``."""
    return EEF_VELOCITY_ACTION.repeat(num_eef) if num_eef > 1 else EEF_VELOCITY_ACTION
