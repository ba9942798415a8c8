"""The imported policies compute the reference's function: numerical fixtures of the authors' code.

``tests/data/reference/fixtures/`` (see its README) holds two snapshots written by the reference
implementation (yjy0625/equibot, small widths, perturbed EMA weights) and, for each sampling case,
an observation, every ``torch.randn`` draw the reference made while sampling, in order, and the
action chunk it returned. Each snapshot is imported with ``equibot import-reference`` (the CLI),
the draws are laid out as our sampler's ``initial_noise`` / ``step_noise`` and the chunk must
match to 1e-5 relative error. Cases: EquiBot and DP, each with DDIM-8 with and without clipping
and DDPM-100 with clipping (the reference's default sampler).

Layout of the draws (fixtures README): EquiBot draws a vector part [B, Hp, 4, 3] (per
end-effector its linear then angular velocity) and a scalar part [B, Hp, 2] (the grippers) per
draw; our action layout is per end-effector ``[gripper, lin_vel, ang_vel]``. DP draws [B, Hp, 14]
already in that order. DDPM draws step noise for every step but the last (t = 0 draws nothing).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from equibot.cli import main as cli_main
from equibot.policies import load_policy

FIXTURES = Path(__file__).parent / "data" / "reference" / "fixtures"
INDEX = json.loads((FIXTURES / "index.json").read_text())
CASES = sorted(INDEX["cases"])
NUM_EEF = 2
TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> dict[str, Path]:
    """Each reference snapshot imported once through the command line."""
    out = {}
    for policy in ("equibot", "dp"):
        directory = tmp_path_factory.mktemp(f"imported_{policy}")
        with pytest.raises(SystemExit) as exited:
            cli_main(["import-reference", str(FIXTURES / f"{policy}_snapshot.pth"), str(directory)])
        assert exited.value.code == 0
        out[policy] = directory
    return out


def to_action_layout(policy: str, draw: list[torch.Tensor]) -> torch.Tensor:
    """One draw of the reference -> [B, Hp, 7E] in our action layout's order."""
    if policy == "dp":
        (x,) = draw
        return x
    vectors, scalars = draw  # [B, Hp, 2E, 3], [B, Hp, E]
    parts = []
    for e in range(NUM_EEF):
        parts += [scalars[..., e : e + 1], vectors[..., 2 * e, :], vectors[..., 2 * e + 1, :]]
    return torch.cat(parts, dim=-1)


def replay_case(name: str, imported: dict[str, Path], dtype=torch.float32, **overrides) -> tuple[torch.Tensor, torch.Tensor]:
    """(our chunk, the reference's chunk) for one fixture case."""
    case = INDEX["cases"][name]
    policy_type = case["policy"]
    sampling = dict(
        noise_scheduler=case["scheduler"],
        num_inference_steps=case["num_inference_steps"],
        clip_sample="per_coordinate" if case["clip_sample"] else "none",
    )
    sampling.update(overrides)
    policy = load_policy(imported[policy_type], **sampling).to(dtype).eval()
    tensors = load_file(FIXTURES / f"{name}.safetensors")
    draws = [tensors[f"draw_{i:03d}"] for i in range(case["draws"])]
    assert [list(d.shape) for d in draws] == case["draw_shapes"]
    per_draw = 2 if policy_type == "equibot" else 1
    groups = [to_action_layout(policy_type, draws[i : i + per_draw]) for i in range(0, len(draws), per_draw)]
    initial_noise, step_noise = groups[0], None
    if case["scheduler"] == "ddpm":
        steps = groups[1:] + [torch.zeros_like(initial_noise)]  # the last step (t = 0) adds no noise
        assert len(steps) == case["num_inference_steps"]
        step_noise = torch.stack(steps).to(dtype)
    batch, horizon = tensors["pc"].shape[:2]
    obs = {"pc": tensors["pc"].to(dtype), "state": tensors["state"].reshape(batch, horizon, -1).to(dtype)}
    with torch.no_grad():
        chunk = policy.predict_action_chunk(obs, initial_noise=initial_noise.to(dtype), step_noise=step_noise)
    return chunk, tensors["action"].to(dtype)


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def test_fixture_index_lists_the_six_cases():
    assert CASES == sorted(f"{p}_{s}" for p in ("equibot", "dp") for s in ("ddim8_clip", "ddim8_noclip", "ddpm100_clip"))


@pytest.mark.parametrize("name", CASES)
def test_imported_policy_reproduces_the_reference_chunk(name, imported):
    chunk, reference = replay_case(name, imported)
    assert reference.abs().max() > 1e-2, "a non-trivial chunk"
    assert relative_error(chunk, reference) <= TOLERANCE


@pytest.mark.parametrize("name", ["equibot_ddim8_clip", "dp_ddim8_clip"])
def test_clipped_ddim_fixture_tells_the_two_ddim_conventions_apart(name, imported):
    """Control: the clipping convention matters in these cases. Sampling without clipping gives a
    chunk far from the reference's, so the match above is a test of how DDIM clips, not luck."""
    chunk, reference = replay_case(name, imported, clip_sample="none")
    assert relative_error(chunk, reference) > 1e-2
