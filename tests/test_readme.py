"""The README's first commands are what CI runs, so a clean clone proves the README is enough."""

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
