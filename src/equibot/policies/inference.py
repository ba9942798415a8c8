"""Inference back-ends of the noise-prediction network: how a policy's denoising work is run.

:meth:`DiffusionPolicyBase.optimize_for_inference` installs one of these on a policy. Whatever the
back-end, the encoder and the sampler (the schedule's ε ↔ x̂₀ arithmetic, clipping, the DDIM/DDPM
update) run in float32 or wider: the schedule's ᾱ_t rounds to 1 in bfloat16 (ᾱ_0 = 0.9994), which
makes ``1 - ᾱ_t`` zero and the clipped ε a division by zero, and the encoder's kNN ranking, the
quadratic forms of its edge layer and its means over points lose all precision in bfloat16. Only
the noise-prediction network, which holds almost all the weights and at batch 1 is bound by reading
them, runs in the back-end. The network's work per chunk is two calls: :meth:`prepare` (the FiLM
conditioning of every denoising step, once per chunk) and :meth:`step` (one denoising step).

Back-ends (``BACKENDS``):

* ``"eager"``: plain PyTorch in the parameters' dtype (the reference);
* ``"bf16"``: the network's weights in bfloat16 (half the bytes per step), its products in
  bfloat16; inputs are cast at the network's boundary and its output back to float32. Fast only
  on CPUs with native bfloat16 arithmetic (AVX-512-BF16 / AMX); elsewhere PyTorch emulates it;
* ``"compile"``: the network's forward compiled by ``torch.compile`` with inductor's weight
  freezing (weights as constants; needs a C++ compiler, minutes of compilation per input shape);
* ``"onnxruntime"``: the FiLM pass and the denoising step exported to ONNX (``torch.onnx.export``)
  and run by ONNX Runtime's CPU provider with as many threads as torch uses. Each distinct set of
  input shapes (batch size, number of inference steps) is exported once, on first use. Needs the
  ``onnx`` extra (``pip install equibot[onnx]``);
* ``"fewcol"``: the network's layers swapped for ones that run batch-1 products and the VN
  nonlinearity on the hand-written AVX2 CPU kernel of :mod:`equibot.kernels.fewcol` (torch custom
  ops ``torch.ops.equibot_fewcol.*``; see :mod:`equibot.kernels.fewcol_modules`). Needs an x86-64
  CPU with AVX2/FMA and a C compiler (the ``fewcol`` extra); choosing it elsewhere raises a
  RuntimeError naming what is missing. A call runs on the kernel only with gradients off, one torch
  thread, float32 on CPU and few columns (batch 1); any other call runs the layers' torch code.
"""

from __future__ import annotations

import io
import warnings
from typing import Any

import torch
from torch import nn
from torch.utils._pytree import tree_flatten, tree_map, tree_unflatten

BACKENDS = ("eager", "bf16", "compile", "onnxruntime", "fewcol")


def cast_floats(tree: Any, dtype: torch.dtype) -> Any:
    """Every floating-point tensor of a nested structure cast to ``dtype`` (others unchanged)."""
    return tree_map(lambda v: v.to(dtype) if torch.is_tensor(v) and v.is_floating_point() else v, tree)


class EagerBackend:
    """The network in PyTorch, in its parameters' dtype."""

    name = "eager"

    def install(self, policy) -> None:
        pass

    def dtype(self, policy) -> torch.dtype:
        return next(policy.noise_pred_net.parameters()).dtype

    def prepare(self, policy, ctx: dict[str, Any], timesteps: torch.Tensor) -> dict[str, Any]:
        return policy._prepare_sampling(ctx, timesteps)

    def step(self, policy, x: torch.Tensor, t: torch.Tensor, ctx: dict[str, Any]) -> torch.Tensor:
        return policy._predict_noise(x, t, ctx)


class BF16Backend(EagerBackend):
    """The network cast to bfloat16; everything around it stays in float32."""

    name = "bf16"

    def install(self, policy) -> None:
        policy.noise_pred_net.to(torch.bfloat16)


class CompileBackend(EagerBackend):
    """The network's forward compiled with inductor and frozen weights."""

    name = "compile"

    def install(self, policy) -> None:
        policy.noise_pred_net.compile(options={"freezing": True})


class _FilmPass(nn.Module):
    """The policy's FiLM pass as a module of tensors: (timesteps [K] float, *ctx) -> flat FiLM list."""

    def __init__(self, policy, keys: list[str]):
        super().__init__()
        self.policy, self.keys = policy, keys

    def forward(self, timesteps: torch.Tensor, *ctx: torch.Tensor) -> list[torch.Tensor]:
        return tree_flatten(self.policy._precompute_film(timesteps, dict(zip(self.keys, ctx))))[0]


class _Step(nn.Module):
    """One denoising step with precomputed FiLM: (x, *ctx, *film) -> ε."""

    def __init__(self, policy, keys: list[str], spec):
        super().__init__()
        self.policy, self.keys, self.spec = policy, keys, spec

    def forward(self, x: torch.Tensor, *args: torch.Tensor) -> torch.Tensor:
        ctx = dict(zip(self.keys, args[: len(self.keys)]))
        film = tree_unflatten(list(args[len(self.keys):]), self.spec)
        return self.policy._predict_noise(x, torch.tensor(0), {**ctx, "film": {0: film}})


class OnnxRuntimeBackend(EagerBackend):
    """The FiLM pass and the denoising step in ONNX Runtime (exported on first use per shape)."""

    name = "onnxruntime"

    def __init__(self):
        import onnxruntime  # noqa: F401  (fail when the back-end is chosen, not at the first chunk)

        self._sessions: dict[Any, Any] = {}
        self._film_specs: dict[Any, Any] = {}

    def _session(self, key, module: nn.Module, args: tuple[torch.Tensor, ...], names: list[str]) -> list[torch.Tensor]:
        """Run the session of ``key`` on ``args``, exporting ``module`` at ``args`` first if needed;
        ``names`` are the ONNX input names of ``args`` (the exporter names them after ``forward``'s
        arguments)."""
        if key not in self._sessions:
            import onnxruntime as ort

            buf = io.BytesIO()
            with torch.no_grad():
                torch.onnx.export(module, args, buf, dynamo=True, optimize=True, verbose=False)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = torch.get_num_threads()
            opts.inter_op_num_threads = 1
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            sess = ort.InferenceSession(buf.getvalue(), opts, providers=["CPUExecutionProvider"])
            used = {i.name for i in sess.get_inputs()}  # an input the graph does not read is dropped
            self._sessions[key] = (sess, [(i, n) for i, n in enumerate(names) if n in used])
        sess, feeds = self._sessions[key]
        out = sess.run(None, {n: args[i].detach().contiguous().numpy() for i, n in feeds})
        return [torch.from_numpy(o) for o in out]

    def prepare(self, policy, ctx: dict[str, Any], timesteps: torch.Tensor) -> dict[str, Any]:
        keys = sorted(k for k, v in ctx.items() if torch.is_tensor(v))
        tensors = tuple(ctx[k] for k in keys)
        t = torch.as_tensor(timesteps).to(tensors[0].dtype)
        key = ("film", tuple(t.shape), tuple((k, tuple(v.shape), v.dtype) for k, v in zip(keys, tensors)))
        if key not in self._film_specs:
            # once per shape: the policy decides whether to precompute (batch x steps), and the
            # eager result gives the structure of the exported graph's outputs
            films = policy._precompute_film(t, ctx)
            self._film_specs[key] = None if films is None else tree_flatten(films)[1]
        spec = self._film_specs[key]
        if spec is None:
            return ctx
        names = ["timesteps"] + [f"ctx_{i}" for i in range(len(tensors))]
        films = tree_unflatten(self._session(key, _FilmPass(policy, keys), (t, *tensors), names), spec)
        return {**ctx, "film": {int(s): f for s, f in zip(timesteps, films)}}

    def step(self, policy, x: torch.Tensor, t: torch.Tensor, ctx: dict[str, Any]) -> torch.Tensor:
        film = policy._film_of(ctx, t)
        if film is None:  # not precomputed (a large batch): PyTorch
            return policy._predict_noise(x, t, ctx)
        keys = sorted(k for k, v in ctx.items() if torch.is_tensor(v))
        tensors = tuple(ctx[k] for k in keys)
        flat, spec = tree_flatten(film)
        key = ("step", tuple(x.shape), x.dtype, tuple((k, tuple(v.shape)) for k, v in zip(keys, tensors)),
               tuple(tuple(f.shape) for f in flat))
        args = (x, *tensors, *flat)
        names = ["x"] + [f"args_{i}" for i in range(len(args) - 1)]
        return self._session(key, _Step(policy, keys, spec), args, names)[0]


class FewcolBackend(EagerBackend):
    """The network's layers on the few-column CPU kernel (swapped in place, same parameters)."""

    name = "fewcol"

    def __init__(self):
        from equibot.kernels import fewcol

        fewcol.check_available()  # fail when the back-end is chosen: no AVX2, no C compiler

    def install(self, policy) -> None:
        from equibot.kernels import fewcol_modules

        if torch.get_num_threads() != 1:
            warnings.warn(f"the fewcol backend's kernel is single-threaded and runs only with torch.set_num_threads(1); "
                          f"with {torch.get_num_threads()} threads the network keeps its torch paths", stacklevel=3)
        fewcol_modules.install(policy.noise_pred_net)


def make_backend(name: str):
    """A back-end object by name (see ``BACKENDS``)."""
    table = {"eager": EagerBackend, "bf16": BF16Backend, "compile": CompileBackend, "onnxruntime": OnnxRuntimeBackend,
             "fewcol": FewcolBackend}
    if name not in table:
        raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")
    return table[name]()
