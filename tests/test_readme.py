"""The README: its first commands are what CI runs (so a clean clone proves the README is enough),
its Python examples run, and its links (and those of docs/, experiments/ and benchmarks/) resolve."""

import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_commands():
    readme = (ROOT / "README.md").read_text()
    block = readme.split("```bash", 1)[1].split("```", 1)[0].strip().splitlines()
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines() if line and not line.startswith(("#", "set ", "cd "))]
    assert block == ci == ["pip install -e '.[dev]'", "python -m pytest -q"]


def test_cli_help_answers(capsys):
    import pytest

    from equibot.cli import build_parser

    parser = build_parser()
    for cmd in ("quickstart", "demos", "train", "eval", "report", "import-reference"):
        with pytest.raises(SystemExit):
            parser.parse_args([cmd, "--help"])
        assert "usage: equibot" in capsys.readouterr().out


def _python_blocks() -> list[str]:
    readme = (ROOT / "README.md").read_text()
    return [part.split("```", 1)[0] for part in readme.split("```python")[1:]]


def test_readme_python_examples_run(tmp_path, monkeypatch):
    """The README's Python examples run as written (the training one shortened to 2 steps)."""
    import numpy as np

    from equibot.data.store import EpisodeStore
    from equibot.tasks import get_task

    api, training = _python_blocks()
    monkeypatch.chdir(tmp_path)
    exec(compile(api, "README-api", "exec"), {})
    assert (tmp_path / "my_policy" / "config.json").is_file()

    task = get_task("pusht")  # a small random store with Push T's layouts stands in for `equibot demos`
    rng = np.random.default_rng(0)
    store = EpisodeStore.create(tmp_path / "data" / "pusht.zarr", task.state_layout, task.action_layout, task.num_points)
    for length in (20, 25):
        store.append_episode(rng.normal(size=(length, task.num_points, 3)), rng.normal(size=(length, task.state_layout.size)),
                             rng.normal(size=(length, task.action_layout.size)))
    store.close()
    assert "steps=2000)" in training and "lr" not in training  # the task's recommended settings, as `equibot train`
    exec(compile(training.replace("steps=2000)", "steps=2, batch_size=4)"), "README-training", "exec"), {})
    run = tmp_path / "runs" / "my_run"
    assert (run / "metrics.jsonl").is_file()
    assert json.loads((run / "train_config.json").read_text())["lr"] == task.train_overrides["lr"]
    from equibot.cli import main

    main(["eval", "--run", str(run), "--setups", "original", "--episodes", "1", "--workers", "1", "--videos", "0",
          "--max-steps", "8"])  # the run is one `equibot eval` accepts
    assert (run / "eval" / "original.json").is_file()


def test_version_and_train_help_state_what_a_new_user_needs(capsys):
    import pytest

    from equibot import __version__
    from equibot.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"equibot {__version__}"
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    for needle in ("Defaults: 1000 steps", "experiments/pusht/README.md", "--steps 30000", "--threads"):
        assert needle in text, needle


def _anchor(heading: str) -> str:
    """GitHub's anchor for a markdown heading."""
    import re

    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_relative_links_in_the_docs_resolve():
    """Every relative link (and #anchor) of README.md, docs/, experiments/ and benchmarks/ points at
    something in the repository."""
    import re

    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "experiments").rglob("*.md")),
             *sorted((ROOT / "benchmarks").glob("*.md"))]
    assert (ROOT / "LICENSE").is_file() and len(files) > 5
    broken = []
    for md in files:
        text = re.sub(r"```.*?```", "", md.read_text(), flags=re.S)
        for target in re.findall(r"\[[^\]]*\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (md.parent / path) if path else md
            if not dest.exists():
                broken.append(f"{md.relative_to(ROOT)}: {target}")
            elif anchor and dest.suffix == ".md":
                headings = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", dest.read_text(), flags=re.S), flags=re.M)
                if anchor not in {_anchor(h) for h in headings}:
                    broken.append(f"{md.relative_to(ROOT)}: {target} (no such heading)")
    assert broken == []
