"""Process-wide settings (``equibot.runtime``) happen at entry points or on request: importing the
package, building a policy or an environment changes neither ``os.environ`` nor malloc's tuning."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

CLEAN_ENV = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}


def _run(code: str) -> str:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=CLEAN_ENV).stdout.strip()


# Dependencies that set variables of their own when imported (gymnasium: PYGAME_HIDE_SUPPORT_PROMPT,
# diffusers through torch's inductor: TORCHINDUCTOR_CACHE_DIR); imported before the comparison.
DEPENDENCIES = "import gymnasium, diffusers, torch, numpy"


def test_importing_the_package_sets_nothing():
    code = (f"import os; {DEPENDENCIES}; before = dict(os.environ)\n"
            "import equibot, equibot.cli, equibot.tasks, equibot.policies, equibot.envs.pusht, equibot.envs.robomimic\n"
            "print(dict(os.environ) == before)")
    assert _run(code) == "True"


@pytest.fixture
def record_process_settings(monkeypatch):
    """Replace the process-wide switches by recorders."""
    import equibot.runtime as runtime

    calls: list[str] = []
    monkeypatch.setattr(runtime, "retain_freed_memory", lambda: calls.append("retain_freed_memory") or True)
    monkeypatch.setattr(runtime, "use_offscreen_rendering", lambda backend="egl": calls.append("use_offscreen_rendering") or backend)
    return calls


def test_building_policies_and_environments_sets_nothing(record_process_settings):
    import diffusers  # noqa: F401  (see DEPENDENCIES)
    import gymnasium  # noqa: F401

    from equibot.envs.pusht import PushTEnv
    from equibot.tasks import build_policy, get_method, get_task

    have = {name: importlib.util.find_spec(name) is not None for name in ("pybullet", "robosuite")}
    if have["robosuite"]:
        import robosuite  # noqa: F401  (it and its cv2 set variables of their own when imported)
    before = dict(os.environ)
    task = get_task("pusht")
    for method in ("equibot", "dp"):
        build_policy(task, get_method(method))
    env = PushTEnv()
    env.reset(seed=0)
    env.close()
    if have["pybullet"]:
        from equibot.envs.mobile.close import BoxClosingEnv

        env = BoxClosingEnv(num_points=64)
        env.reset(seed=0)
        env.close()
    if have["robosuite"]:
        from equibot.envs.robomimic import RobomimicEnv

        env = RobomimicEnv("can", num_points=64, image_size=(48, 64))
        env.close()
    assert dict(os.environ) == before
    assert record_process_settings == []


def test_the_command_line_chooses_offscreen_rendering(monkeypatch, tmp_path, record_process_settings):
    from equibot.cli import main

    with pytest.raises(SystemExit):  # no runs there: the command fails after its setup
        main(["report", "--runs", str(tmp_path), "--out", str(tmp_path / "out")])
    assert record_process_settings == ["use_offscreen_rendering"]


def test_use_offscreen_rendering_keeps_a_chosen_backend(monkeypatch):
    from equibot.runtime import use_offscreen_rendering

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    assert use_offscreen_rendering() == "egl" and os.environ["MUJOCO_GL"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert use_offscreen_rendering() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the headless check is Linux's")
def test_a_headless_robomimic_env_without_a_backend_says_what_to_do():
    code = ("from equibot.envs.robomimic import RobomimicEnv\n"
            "try:\n    RobomimicEnv('can')\nexcept RuntimeError as e:\n    print(e)\n")
    out = _run(code)
    assert "MUJOCO_GL" in out and "use_offscreen_rendering" in out
