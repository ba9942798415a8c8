"""Import policies trained with the authors' reference code (``yjy0625/equibot``).

A reference checkpoint is the ``torch.save`` dict that the authors' ``save_snapshot`` writes::

    actor             policy state_dict (with ``nets.*`` / ``*_handle.*`` aliases) - not used
    ema_model         the EMA weights {``encoder.*``, ``noise_pred_net.*``} - what inference uses
    pc_scale          0-d tensor (EquiBot only): the encoder's ``target_norm``
    pc_normalizer     {"min", "max"} tensors
    state_normalizer  {"min", "max"} tensors
    ac_normalizer     {"min", "max"} tensors

:func:`import_reference_checkpoint` reads it with ``torch.load(..., weights_only=True)`` (never a
full unpickling), infers the architecture from the tensor shapes, maps the EMA weights and the
normalisation statistics onto :class:`~equibot.policies.EquiBotPolicy` or
:class:`~equibot.policies.DiffusionPolicy`, and writes an ordinary ``save_pretrained`` directory.
The imported policy computes the same function as the reference: the same canonical conditioning,
the same ε from the same noisy canonical chunk, and therefore the same action chunk from the same
observation and noise (DDPM-100 with per-coordinate clipping of x̂₀, the reference's sampler).

Weights
-------
Every EMA tensor maps 1:1 by name (our modules use the reference's sub-module names), except the
first FiLM layer of every EquiBot residual block, ``noise_pred_net.*.cond_encoder_l1.lin.weight``
[F, Vc], which is the only consumer of the vector conditioning (the scalar gate ``sv_linear`` reads
the scalar cond, the VN activation acts on its F output channels). Its columns are permuted frame by
frame, because the two codes order the state 3-vectors of a frame differently (c = latent channels,
E = end-effectors, Vc = Ho·(c + 4E))::

    reference, per frame:  [latent (c), pos_0..pos_{E-1}, dir1_0.., dir2_0.., gravity_0..]
    ours (layout order):   [latent (c), pos_0, dir1_0, dir2_0, gravity_0, pos_1, dir1_1, ...]

so our channel ``f·(c+4E) + c + 4e + k`` (k = 0 pos, 1 dir1, 2 dir2, 3 gravity) is reference channel
``f·(c+4E) + c + kE + e``, and ``W_ours = W_ref[:, perm]`` (see :func:`cond_channel_permutation`).
The action channels already agree: vectors [e0_lin, e0_ang, e1_lin, e1_ang, ...] and scalars
[e0_grip, e1_grip, ...] are what our action layout (per eef [gripper, lin_vel, ang_vel]) routes to
the U-Net. The Diffusion Policy weights need no change: the reference's global cond per frame is
[PointNet feature (h), normalised state (13E, eef-major = our layout order)], as in ours.

EquiBot normalisation (the reference's ``EquiBotAgent``)
------------------------------------------
The reference normalises with ``n(x) = (x - min)/(max - min + 1e-12)``. Let ``d`` be the (isotropic)
denominator of ``state_normalizer`` (min 0, max = v_max, the largest linear-velocity coordinate),
which the reference also applies to the cloud (``load_snapshot`` sets ``pc_normalizer =
state_normalizer``), and T = ``pc_scale``. With c, r the centroid and mean radius of the last raw
frame:

* reference: centre ``c/d``, scale ``s_ref = (r/d)/T``; ours (raw cloud, ``target_norm = T``):
  centre ``c``, scale ``s = r/T = d·s_ref``;
* backbone input: reference ``(pc/d - c/d)/s_ref = (pc - c)/(d·s_ref) = (pc - c)/s`` - identical, so
  the latent is the same;
* state positions: reference ``(pos/d - c/d)/s_ref = (pos - c)/s`` - ours with state scale 1
  (any ``min`` cancels in the centring as well);
* linear velocity: reference ``(v/d_ac)/s_ref``; with ``d_ac = d`` (the reference builds the state
  normaliser from the action statistics) this is ``v/(d·s_ref) = v/s`` - ours with action scale 1
  and offset 0. ``d`` cancels exactly: this is why the v_max division is not stored anywhere;
* directions (eef rotation columns, gravity) enter raw: scale 1; the gripper state enters the
  scalar cond raw: offset 0, scale 1;
* angular velocity (a direction field, not canonically scaled): ``ω/(ω_max + 1e-12)`` - isotropic
  scale ``ω_max + 1e-12`` (1e-12 when the demos have ω ≡ 0, as the reference's do; then the policy
  outputs ω = 0 exactly like the reference);
* gripper action: offset ``min`` (0), scale ``max - min + 1e-12``.

The output side inverts the same maps; the only difference is the reference's ``unnormalize``,
``x·(max - min) + min`` without the 1e-12, i.e. a difference of at most 1e-12·|x|.

Diffusion Policy normalisation (the reference's ``DPAgent``)
-----------------------------------------------
Per-dimension min-max to [0, 1] for the cloud (per axis), the state (13E) and the action (7E):
``Normalizer(offset=min, scale=max - min + 1e-12)``, reproduced exactly - including dimensions that
are constant in the training data, which the reference divides by 1e-12 (the summary lists them).
The reference clips x̂₀ at ±1 in that [0, 1]-normalised space; ``clip_sample="per_coordinate"``
does the same.

Denominators are computed in the checkpoint's float32 exactly as the reference computes them (so
DP's normalised inputs are bit-identical to the reference's; EquiBot's agree up to rounding, since
the v_max division that cancels is not performed).

Sampling: the default config keeps the reference's DDPM with 100 steps; ``noise_scheduler="ddim"``,
``num_inference_steps=8`` etc. may be passed as overrides. ``clip_sample="per_coordinate"`` clips x̂₀
as diffusers' ``clip_sample=True`` does with either scheduler (for DDIM, the direction term keeps the
network's ε: ``use_clipped_model_output=False``, diffusers' default and the reference's), so the
imported policy reproduces the reference's chunks with both samplers
(``tests/test_reference_fixtures.py`` checks this against fixtures of the authors' code).
"""

from __future__ import annotations

import math
import os
import pickle
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .data.normalize import Normalizer
from .io import describe_weight_mismatch
from .layouts import eef_state_layout, eef_velocity_action_layout
from .nn.vec_unet1d import VecConditionalResidualBlock1D
from .policies.base import DiffusionPolicyBase
from .policies.config import DiffusionPolicyConfig, EquiBotConfig
from .policies.dp import DiffusionPolicy
from .policies.equibot import EquiBotPolicy

POLICY_TYPES = ("equibot", "dp")
EPS = 1e-12  # the reference Normalizer's epsilon
STATE_DIM, ACTION_DIM = 13, 7  # per end-effector, the reference's 7-DoF format
STATE_ROLES = ("eef_pos", "eef_rot_x", "eef_rot_z", "gravity")  # the reference's 3-vector groups, in its order

# Inferred from the weights; an override must agree with them.
_INFERRED = {
    "equibot": ("encoder_hidden_dim", "encoder_latent_dim", "encoder_layers", "down_dims", "kernel_size",
                "cond_predict_scale", "obs_horizon", "diffusion_step_embed_dim", "state_layout", "action_layout"),
    "dp": ("encoder_hidden_dim", "encoder_layers", "down_dims", "kernel_size", "cond_predict_scale",
           "obs_horizon", "diffusion_step_embed_dim", "state_layout", "action_layout"),
}


@dataclass
class ImportSummary:
    """What an import did (``str()`` gives a readable report)."""

    source: str
    policy_type: str
    num_eef: int
    config: dict[str, Any]
    num_tensors: int
    num_parameters: int
    permuted: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    out_dir: str | None = None

    def __str__(self) -> str:
        cfg = self.config
        lines = [
            f"imported reference {self.policy_type} checkpoint {self.source}",
            f"  end-effectors {self.num_eef}, obs_horizon {cfg['obs_horizon']}, encoder hidden {cfg['encoder_hidden_dim']}, "
            f"down_dims {list(cfg['down_dims'])}, kernel {cfg['kernel_size']}",
            f"  sampler {cfg['noise_scheduler']} ({cfg['num_inference_steps']} of {cfg['num_train_timesteps']} steps), "
            f"clip_sample {cfg['clip_sample']}",
            f"  {self.num_tensors} EMA tensors mapped ({len(self.permuted)} with permuted conditioning columns), "
            f"{self.num_parameters:,} parameters",
        ]
        lines += [f"  note: {n}" for n in self.notes]
        if self.out_dir:
            lines.append(f"  written to {self.out_dir}")
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# Loading and validation
# ------------------------------------------------------------------------------------------------


def load_reference_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with clear errors.

    Raises ValueError naming the file if it is missing, not a torch file, needs full unpickling,
    or lacks the entries a reference checkpoint has.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"reference checkpoint {path} does not exist")
    if path.is_dir():
        raise ValueError(
            f"{path} is a directory, not a reference checkpoint file (.pth); "
            "a directory with config.json is already an equibot checkpoint: load it with equibot.policies.load_policy()"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=_is_zip(path))
    except pickle.UnpicklingError as e:
        raise ValueError(
            f"{path} could not be loaded with weights_only=True ({_first_line(e)}): it holds objects other than "
            "tensors and dicts, so it is not a reference checkpoint (refusing to unpickle it in full)"
        ) from e
    except Exception as e:  # not a torch file: zip/magic-number errors, EOF, ...
        raise ValueError(f"{path} is not a readable torch checkpoint ({type(e).__name__}: {_first_line(e)})") from e
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path} holds a {type(ckpt).__name__}, not the dict of a reference checkpoint")
    _check_entries(ckpt, path)
    return ckpt


def _is_zip(path: Path) -> bool:
    try:
        return zipfile.is_zipfile(path)
    except OSError:
        return False


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def _check_entries(ckpt: dict[str, Any], path: Path) -> None:
    found = sorted(map(str, ckpt))
    if "ema_model" not in ckpt:
        raise ValueError(
            f"{path} has no 'ema_model' entry (it has {found}); a reference checkpoint saved by "
            "EquiBotAgent/DPAgent.save_snapshot holds actor, ema_model, pc_normalizer, state_normalizer, ac_normalizer"
        )
    ema = ckpt["ema_model"]
    if not isinstance(ema, dict) or not ema or not all(torch.is_tensor(v) for v in ema.values()):
        raise ValueError(f"{path}: 'ema_model' must be a non-empty dict of tensors (a state_dict)")
    for key in ("state_normalizer", "ac_normalizer"):
        if key not in ckpt:
            raise ValueError(f"{path} has no {key!r} entry (it has {found}); the normalisation statistics are needed")
        _stats(ckpt, key, path)


def _stats(ckpt: dict[str, Any], key: str, path: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """(min, max) of a reference normaliser as float32 [D] tensors, validated."""
    entry = ckpt[key]
    if not isinstance(entry, dict) or "min" not in entry or "max" not in entry:
        raise ValueError(f"{path}: {key!r} must be a dict with 'min' and 'max' tensors")
    lo, hi = entry["min"], entry["max"]
    if not (torch.is_tensor(lo) and torch.is_tensor(hi)) or lo.shape != hi.shape or lo.dim() != 1:
        raise ValueError(f"{path}: {key!r} min/max must be 1-d tensors of one shape")
    lo, hi = lo.detach().float().cpu(), hi.detach().float().cpu()
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise ValueError(f"{path}: {key!r} holds NaN or inf statistics")
    if bool((hi - lo < 0).any()):
        raise ValueError(f"{path}: {key!r} has max < min in some dimension")
    return lo, hi


def _denominator(lo: torch.Tensor, hi: torch.Tensor) -> np.ndarray:
    """The reference's ``max - min + 1e-12``, computed in float32 as it does, as float64."""
    return (hi - lo + EPS).double().numpy()


def _ema_state(ckpt: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The EMA state_dict with the reference's own key fixes (drop ``*handle*``, ``encoder.encoder``)."""
    out = {}
    for k, v in ckpt["ema_model"].items():
        if "handle" in k:
            continue
        out[k.replace("encoder.encoder", "encoder")] = v
    return out


def detect_policy_type(ckpt: dict[str, Any]) -> str | None:
    """``"equibot"``, ``"dp"`` or None, from the EMA keys (EquiBot's encoder has a ``backbone``)."""
    ema = _ema_state(ckpt)
    if "encoder.backbone.conv_in.lin.weight" in ema:
        return "equibot"
    if "encoder.conv_in.weight" in ema:
        return "dp"
    return None


# ------------------------------------------------------------------------------------------------
# Architecture inference
# ------------------------------------------------------------------------------------------------


def _need(ema: dict[str, torch.Tensor], key: str, path: Path, what: str) -> torch.Tensor:
    if key not in ema:
        raise ValueError(f"{path}: 'ema_model' lacks {key!r}, needed to infer {what}; is this a reference {what.split()[0]} checkpoint?")
    return ema[key]


def _count(ema: dict[str, torch.Tensor], pattern: str) -> int:
    rx = re.compile(pattern)
    return len({m.group(1) for k in ema if (m := rx.match(k))})


def _num_eef(ckpt: dict[str, Any], path: Path, dp: bool) -> int:
    ac_lo, _ = _stats(ckpt, "ac_normalizer", path)
    if ac_lo.numel() % ACTION_DIM:
        raise ValueError(
            f"{path}: the action normaliser has {ac_lo.numel()} dims, not a multiple of {ACTION_DIM}; "
            "only the reference's 7-DoF format (gripper, linear and angular velocity per end-effector) is supported"
        )
    e = ac_lo.numel() // ACTION_DIM
    if dp:
        st_lo, _ = _stats(ckpt, "state_normalizer", path)
        if st_lo.numel() != STATE_DIM * e:
            raise ValueError(
                f"{path}: the state normaliser has {st_lo.numel()} dims but {e} end-effectors need {STATE_DIM * e} "
                "(the 13-d per-eef state; goal-conditioned 16-d states are not supported)"
            )
    return e


def _infer_equibot(ckpt: dict[str, Any], path: Path) -> tuple[dict[str, Any], int]:
    ema = _ema_state(ckpt)
    what = "equibot architecture"
    h = _need(ema, "encoder.backbone.conv_in.lin.weight", path, what).shape[0]
    c = _need(ema, "encoder.backbone.conv_out.weight", path, what).shape[0]
    layers = _count(ema, r"encoder\.backbone\.layers\.(\d+)\.")
    levels = _count(ema, r"noise_pred_net\.down_modules\.(\d+)\.")
    if layers == 0 or levels == 0:
        raise ValueError(f"{path}: cannot find the encoder layers / U-Net levels in 'ema_model'")
    conv = [_need(ema, f"noise_pred_net.down_modules.{i}.0.blocks.0.block.0.conv.weight", path, what) for i in range(levels)]
    down_dims = tuple(int(w.shape[0]) for w in conv)
    kernel = int(conv[0].shape[-1])
    e = _num_eef(ckpt, path, dp=False)
    out_vec = _need(ema, "noise_pred_net.final_conv.1.conv.weight", path, what).shape[0]
    if out_vec != 2 * e:
        raise ValueError(f"{path}: the U-Net outputs {out_vec} action vectors, but {e} end-effectors (action normaliser) need {2 * e}")
    fusion = _need(ema, "noise_pred_net.scalar_fusion_module.lin.sv_linear.weight", path, what)
    if fusion.shape[1] != e:
        raise ValueError(f"{path}: the U-Net takes {fusion.shape[1]} scalar actions, but {e} end-effectors need {e}")
    l1 = _need(ema, "noise_pred_net.mid_modules.0.cond_encoder_l1.lin.weight", path, what)
    vc = int(l1.shape[1])
    per_frame = c + 4 * e
    if vc % per_frame:
        raise ValueError(
            f"{path}: the vector conditioning has {vc} channels, not a multiple of c + 4E = {per_frame}; "
            "only the 13-d per-eef state (pos, two rotation columns, gravity, gripper) is supported"
        )
    ho = vc // per_frame
    dsed = int(_need(ema, "noise_pred_net.diffusion_step_encoder.1.weight", path, what).shape[1])
    sc = int(_need(ema, "noise_pred_net.mid_modules.0.cond_encoder_l1.lin.sv_linear.weight", path, what).shape[1])
    if sc != dsed + ho * e:
        raise ValueError(f"{path}: the scalar conditioning has {sc} inputs, expected timestep embedding {dsed} + Ho·E = {ho * e}")
    predict_scale = "noise_pred_net.mid_modules.0.cond_encoder_l2.vs_linear.weight" in ema
    cfg = dict(
        encoder_hidden_dim=h, encoder_latent_dim=c, encoder_layers=layers, down_dims=down_dims, kernel_size=kernel,
        cond_predict_scale=predict_scale, obs_horizon=ho, diffusion_step_embed_dim=None if dsed == vc else dsed,
        state_layout=eef_state_layout(e), action_layout=eef_velocity_action_layout(e),
    )
    return cfg, e


def _infer_dp(ckpt: dict[str, Any], path: Path) -> tuple[dict[str, Any], int]:
    ema = _ema_state(ckpt)
    what = "dp architecture"
    h = int(_need(ema, "encoder.conv_in.weight", path, what).shape[0])
    c = int(_need(ema, "encoder.conv_out.weight", path, what).shape[0])
    if c != h:
        raise ValueError(f"{path}: the PointNet has hidden {h} but output {c}; equibot's DP uses c = h as the reference does")
    layers = _count(ema, r"encoder\.layers\.(\d+)\.")
    levels = _count(ema, r"noise_pred_net\.down_modules\.(\d+)\.")
    if layers == 0 or levels == 0:
        raise ValueError(f"{path}: cannot find the encoder layers / U-Net levels in 'ema_model'")
    conv = [_need(ema, f"noise_pred_net.down_modules.{i}.0.blocks.0.block.0.weight", path, what) for i in range(levels)]
    down_dims = tuple(int(w.shape[0]) for w in conv)
    kernel = int(conv[0].shape[-1])
    e = _num_eef(ckpt, path, dp=True)
    out = _need(ema, "noise_pred_net.final_conv.1.weight", path, what).shape[0]
    if out != ACTION_DIM * e:
        raise ValueError(f"{path}: the U-Net outputs {out} action dims, but the action normaliser has {ACTION_DIM * e}")
    dsed = int(_need(ema, "noise_pred_net.diffusion_step_encoder.1.weight", path, what).shape[1])
    film = _need(ema, "noise_pred_net.mid_modules.0.cond_encoder.1.weight", path, what)
    gcd = int(film.shape[1]) - dsed
    per_frame = h + STATE_DIM * e
    if gcd <= 0 or gcd % per_frame:
        raise ValueError(f"{path}: the global conditioning has {gcd} dims, not a multiple of h + 13E = {per_frame}")
    ho = gcd // per_frame
    predict_scale = int(film.shape[0]) == 2 * down_dims[-1]
    cfg = dict(
        encoder_hidden_dim=h, encoder_layers=layers, down_dims=down_dims, kernel_size=kernel,
        cond_predict_scale=predict_scale, obs_horizon=ho, diffusion_step_embed_dim=None if dsed == gcd else dsed,
        state_layout=eef_state_layout(e), action_layout=eef_velocity_action_layout(e),
    )
    return cfg, e


def _make_config(policy_type: str, inferred: dict[str, Any], overrides: dict[str, Any], path: Path):
    cls = EquiBotConfig if policy_type == "equibot" else DiffusionPolicyConfig
    for key in _INFERRED[policy_type]:
        if key in overrides:
            want = overrides[key]
            if isinstance(want, list):
                want = tuple(want)
            if want != inferred[key]:
                raise ValueError(
                    f"{path}: override {key}={overrides[key]!r} contradicts the checkpoint's weights ({inferred[key]!r})"
                )
    kwargs = dict(clip_sample="per_coordinate")  # the reference's diffusers clip_sample=True
    kwargs.update(overrides)
    kwargs.update(inferred)
    try:
        return cls.preset("reference", **kwargs)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: invalid configuration for the imported policy: {e}") from e


# ------------------------------------------------------------------------------------------------
# Weight and normaliser mapping
# ------------------------------------------------------------------------------------------------


def cond_channel_permutation(state_layout, obs_horizon: int, latent_dim: int) -> np.ndarray:
    """Index array ``perm`` [Ho·(c + n)] with ``cond_ours[:, j] = cond_ref[:, perm[j]]``.

    Our per-frame vector conditioning is [latent (c), state 3-vectors in layout order]; the
    reference's is [latent (c), positions of all eefs, dir1 of all, dir2 of all, gravity of all].
    Hence ``W_ours = W_ref[:, perm]`` for a weight acting on the conditioning channels.
    ``state_layout`` must be the per-eef 13-d layout (:func:`equibot.layouts.eef_state_layout`).
    """
    roles, eefs = [], []
    for f in state_layout.fields:
        if f.kind == "scalar":
            continue
        prefix, _, role = f.name.rpartition("/")
        if role not in STATE_ROLES or f.size != 3:
            raise ValueError(f"state field {f.name!r} is not one of the reference's 3-vector groups {STATE_ROLES}")
        e = int(prefix[len("robot"):]) if prefix else 0
        roles.append(STATE_ROLES.index(role))
        eefs.append(e)
    n_eef = max(eefs) + 1
    if len(roles) != len(STATE_ROLES) * n_eef or len(set(zip(roles, eefs))) != len(roles):
        raise ValueError("state layout does not hold each of the reference's 3-vector groups once per end-effector")
    within = np.array([latent_dim + k * n_eef + e for k, e in zip(roles, eefs)])
    frame = np.concatenate([np.arange(latent_dim), within])
    per = latent_dim + len(within)
    return np.concatenate([f * per + frame for f in range(obs_horizon)])


def _conditioning_weight_keys(policy: EquiBotPolicy) -> list[str]:
    """The weights that read the vector conditioning: the first FiLM layer of every residual block."""
    return [
        f"noise_pred_net.{name}.cond_encoder_l1.lin.weight"
        for name, m in policy.noise_pred_net.named_modules()
        if isinstance(m, VecConditionalResidualBlock1D)
    ]


def _map_weights(policy: DiffusionPolicyBase, ckpt: dict[str, Any], path: Path) -> tuple[dict[str, torch.Tensor], list[str]]:
    ema = _ema_state(ckpt)
    own = policy.state_dict()
    problem = describe_weight_mismatch(own, ema)
    if problem:
        raise ValueError(f"{path}: the EMA weights do not fit the inferred {policy.policy_type} architecture: {problem}")
    state = {k: ema[k].detach().to(dtype=own[k].dtype) for k in own}
    permuted: list[str] = []
    if isinstance(policy, EquiBotPolicy):
        cfg = policy.config
        perm = torch.as_tensor(cond_channel_permutation(cfg.state_layout, cfg.obs_horizon, cfg.encoder_latent_dim))
        for key in _conditioning_weight_keys(policy):
            w = state[key]
            if w.shape[1] != len(perm):
                raise ValueError(f"{path}: {key} has {w.shape[1]} input channels, the conditioning {len(perm)}")
            state[key] = w[:, perm].contiguous()
            permuted.append(key)
    return state, permuted


def _equibot_normalization(ckpt: dict[str, Any], cfg: EquiBotConfig, e: int, path: Path, notes: list[str]) -> dict[str, Any]:
    if "pc_scale" not in ckpt:
        raise ValueError(f"{path} has no 'pc_scale' entry, which an EquiBot reference checkpoint needs (the encoder's target_norm)")
    pc_scale = ckpt["pc_scale"]
    try:
        target = float(pc_scale)
    except (TypeError, ValueError, RuntimeError) as e_:
        raise ValueError(f"{path}: 'pc_scale' must be a number or 0-d tensor, got {type(pc_scale).__name__}") from e_
    if not (math.isfinite(target) and target > 0):
        raise ValueError(f"{path}: 'pc_scale' = {target} must be positive and finite")

    st_lo, st_hi = _stats(ckpt, "state_normalizer", path)
    if st_lo.numel() != 3:
        raise ValueError(f"{path}: an EquiBot state normaliser has 3 dims (it scales positions), got {st_lo.numel()}")
    d_state = _denominator(st_lo, st_hi)
    if np.ptp(d_state) > 1e-6 * d_state.max():
        raise ValueError(f"{path}: the state/cloud normaliser scales x, y, z differently ({d_state.tolist()}); not SIM(3)-expressible")
    if "pc_normalizer" in ckpt:
        pc_lo, pc_hi = _stats(ckpt, "pc_normalizer", path)
        if pc_lo.shape != st_lo.shape or not (torch.equal(pc_lo, st_lo) and torch.equal(pc_hi, st_hi)):
            notes.append("pc_normalizer differs from state_normalizer; like the reference's load_snapshot, "
                         "the state normaliser is used for the cloud")

    ac_lo, ac_hi = _stats(ckpt, "ac_normalizer", path)
    d_ac = _denominator(ac_lo, ac_hi)
    lo = ac_lo.double().numpy()
    layout = cfg.action_layout
    offset, scale = np.zeros(layout.size), np.ones(layout.size)
    for i in range(e):
        p = "" if e == 1 else f"robot{i}/"
        g, lin, ang = layout.slices[p + "gripper"], layout.slices[p + "lin_vel"], layout.slices[p + "ang_vel"]
        # Reference action dims of eef i: 7i gripper, 7i+1..3 linear, 7i+4..6 angular (= our layout slices).
        assert (g.start, lin.start, ang.start) == (7 * i, 7 * i + 1, 7 * i + 4)
        offset[g], scale[g] = lo[g], d_ac[g]
        if np.any(lo[lin] != 0) or np.any(np.abs(d_ac[lin] - d_state[0]) > 1e-6 * d_state[0]):
            raise ValueError(
                f"{path}: the linear-velocity normaliser of eef {i} (min {lo[lin].tolist()}, scale {d_ac[lin].tolist()}) is not "
                f"the state/cloud one (min 0, scale {d_state[0]}); the reference builds one from the other, and only then "
                "does the scale cancel in the canonicalisation"
            )
        if np.any(lo[ang] != 0) or np.ptp(d_ac[ang]) > 1e-6 * d_ac[ang].max():
            raise ValueError(
                f"{path}: the angular-velocity normaliser of eef {i} must be symmetric (min 0) with one scale for x, y, z; "
                f"got min {lo[ang].tolist()}, scale {d_ac[ang].tolist()}"
            )
        scale[ang] = d_ac[ang]
        if float(ac_hi[ang].max() - ac_lo[ang].min()) == 0:
            notes.append(f"eef {i}: angular-velocity max is 0 (demos without rotation), so the policy outputs ω = 0, as the reference does")
        if float(ac_hi[g.start] - ac_lo[g.start]) == 0:
            notes.append(f"eef {i}: gripper action range is 0; the reference divides by 1e-12 and so does the import")
    return {
        "target_norm": target,
        "state": Normalizer.identity(cfg.state_layout.size),
        "action": Normalizer(offset, scale),
    }


def _dp_normalization(ckpt: dict[str, Any], cfg: DiffusionPolicyConfig, path: Path, notes: list[str]) -> dict[str, Any]:
    if "pc_normalizer" not in ckpt:
        raise ValueError(f"{path} has no 'pc_normalizer' entry, which a DP reference checkpoint needs")
    out = {}
    for key, ours, dim in (("pc_normalizer", "pc", 3), ("state_normalizer", "state", cfg.state_layout.size),
                           ("ac_normalizer", "action", cfg.action_layout.size)):
        lo, hi = _stats(ckpt, key, path)
        if lo.numel() != dim:
            raise ValueError(f"{path}: {key!r} has {lo.numel()} dims, the {ours} needs {dim}")
        out[ours] = Normalizer(lo.double().numpy(), _denominator(lo, hi))
        const = [int(i) for i in torch.nonzero(hi - lo == 0).flatten()]
        if const:
            notes.append(f"{ours} dims {const} were constant in the reference's statistics: they are divided by 1e-12 as the "
                         "reference does (inputs that differ from the training value blow up)")
    return out


# ------------------------------------------------------------------------------------------------
# Entry points
# ------------------------------------------------------------------------------------------------


def convert_reference_checkpoint(
    ckpt_path: str | os.PathLike, policy_type: str | None = None, **config_overrides: Any
) -> tuple[DiffusionPolicyBase, ImportSummary]:
    """Build the equibot policy equivalent to a reference checkpoint (nothing is written).

    ``config_overrides`` set config fields that the weights do not determine (e.g.
    ``noise_scheduler="ddim", num_inference_steps=8``, ``pred_horizon``, ``knn``, ``n_groups``,
    ``clip_sample``); an override of a field inferred from the weights must agree with them.
    """
    path = Path(ckpt_path)
    if policy_type is not None and policy_type not in POLICY_TYPES:
        raise ValueError(f"policy_type must be one of {POLICY_TYPES} or None (detect), got {policy_type!r}")
    ckpt = load_reference_checkpoint(path)
    detected = detect_policy_type(ckpt)
    if detected is None:
        raise ValueError(
            f"{path}: cannot tell the policy type from 'ema_model' (no encoder.backbone.conv_in.lin.weight for EquiBot, "
            "no encoder.conv_in.weight for DP); is it a point-cloud reference checkpoint?"
        )
    if policy_type is not None and policy_type != detected:
        raise ValueError(f"{path}: policy_type={policy_type!r} was requested, but the weights are those of a {detected!r} policy")
    policy_type = detected

    if policy_type == "equibot":
        inferred, e = _infer_equibot(ckpt, path)
    else:
        inferred, e = _infer_dp(ckpt, path)
    cfg = _make_config(policy_type, inferred, config_overrides, path)
    try:
        policy: DiffusionPolicyBase = EquiBotPolicy(cfg) if policy_type == "equibot" else DiffusionPolicy(cfg)
    except (TypeError, ValueError) as e:  # e.g. an n_groups override that does not divide the widths
        raise ValueError(f"{path}: cannot build the imported {policy_type} policy: {e}") from e

    notes: list[str] = []
    state, permuted = _map_weights(policy, ckpt, path)
    policy.load_weights(state, source=str(path))
    if policy_type == "equibot":
        stats = _equibot_normalization(ckpt, cfg, e, path, notes)
    else:
        stats = _dp_normalization(ckpt, cfg, path, notes)
    policy.set_normalization(stats)
    policy.eval()
    summary = ImportSummary(
        source=str(path), policy_type=policy_type, num_eef=e, config=cfg.to_dict(), num_tensors=len(state),
        num_parameters=sum(p.numel() for p in policy.parameters()), permuted=permuted, notes=notes,
    )
    return policy, summary


def import_reference_checkpoint(
    ckpt_path: str | os.PathLike, out_dir: str | os.PathLike, policy_type: str | None = None, **config_overrides: Any
) -> Path:
    """Convert a reference checkpoint (``ckpt*.pth``) into an equibot checkpoint directory.

    Args:
        ckpt_path: the ``.pth`` file saved by the reference code's ``save_snapshot``.
        out_dir: where ``config.json`` and ``model.safetensors`` are written (created if needed).
        policy_type: ``"equibot"``, ``"dp"`` or None to detect it from the weights.
        **config_overrides: config fields the weights do not determine (see
            :func:`convert_reference_checkpoint`); the default is the reference's DDPM-100 with
            per-coordinate clipping.

    Returns the output directory. Raises ValueError (naming the file) on anything that is not a
    reference checkpoint or cannot be expressed exactly.
    """
    return Path(_import(ckpt_path, out_dir, policy_type, config_overrides).out_dir)


def _import(ckpt_path: str | os.PathLike, out_dir: str | os.PathLike, policy_type: str | None, overrides: dict[str, Any]) -> ImportSummary:
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output path {out} exists and is not a directory")
    policy, summary = convert_reference_checkpoint(ckpt_path, policy_type, **overrides)
    policy.save_pretrained(out)
    summary.out_dir = str(out)
    return summary


def main_args(ckpt: str | os.PathLike, out_dir: str | os.PathLike, policy_type: str | None = None, **config_overrides: Any) -> int:
    """CLI helper: import, print the summary, return exit code 0 (errors propagate as ValueError)."""
    print(_import(ckpt, out_dir, policy_type, config_overrides))
    return 0


__all__ = [
    "import_reference_checkpoint", "convert_reference_checkpoint", "load_reference_checkpoint", "detect_policy_type",
    "cond_channel_permutation", "main_args", "ImportSummary",
]
