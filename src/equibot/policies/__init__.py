"""Policies: one module per method, all sharing :mod:`equibot.policies.base`."""

from .base import POLICY_TYPES, CheckpointError, DiffusionPolicyBase, load_policy
from .config import DiffusionPolicyConfig, DP3Config, EquiBotConfig, PolicyConfig
from .dp import DiffusionPolicy
from .dp3 import DP3Policy
from .equibot import EquiBotPolicy
from .equivact import EquivActConfig, EquivActDiffusionConfig, EquivActDiffusionPolicy, EquivActPolicy  # noqa: F401

__all__ = [
    "POLICY_TYPES", "CheckpointError", "DiffusionPolicyBase", "load_policy", "PolicyConfig",
    "EquiBotConfig", "EquiBotPolicy", "DiffusionPolicyConfig", "DiffusionPolicy",
    "DP3Config", "DP3Policy",
]
