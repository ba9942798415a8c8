"""equibot: SIM(3)-equivariant diffusion policies for point-cloud robot learning.

Public API::

    from equibot import SIM3, Layout, EquiBotConfig, EquiBotPolicy, DiffusionPolicyConfig, DiffusionPolicy
"""

from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "SIM3": "equibot.geometry",
    "Layout": "equibot.geometry",
    "Field": "equibot.geometry",
    "EquiBotConfig": "equibot.policies.equibot",
    "EquiBotPolicy": "equibot.policies.equibot",
    "DiffusionPolicyConfig": "equibot.policies.dp",
    "DiffusionPolicy": "equibot.policies.dp",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    # Imported lazily so that `import equibot` stays cheap (torch is imported only when needed).
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'equibot' has no attribute {name!r}")
