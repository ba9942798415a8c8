"""The READMEs' condensed result tables (experiments/condensed_table.py) and that they match the
committed results they are printed from."""

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
from condensed_table import condensed  # noqa: E402


def _entry(mean, success, seed_means):
    return {"mean": mean, "std": 0.1, "success_rate": success, "n": 50 * len(seed_means),
            "train_seeds": {str(i): {"mean": m, "success_rate": success, "n": 50} for i, m in enumerate(seed_means)},
            "seed_mean": mean, "seed_std": 0.0 if len(seed_means) == 1 else 0.05}


def test_a_spread_over_training_seeds_is_shown_only_where_there_are_several_seeds():
    results = {"equibot": {"original": _entry(0.9, 1.0, [0.9]), "RSP": _entry(0.8, 0.5, [0.8])},
               "dp": {"original": _entry(0.7, 0.25, [0.65, 0.75]), "RSP": _entry(0.1, 0.0, [0.05, 0.15])}}
    lines = condensed(results).splitlines()
    assert lines[0] == "| Method | training seeds | Original | R+S+P |"
    assert lines[2] == "| EquiBot | 1 | 0.900 (100 %) | 0.800 (50 %) |"
    assert lines[3] == "| DP | 2 | 0.700 ± 0.050 (25 %) | 0.100 ± 0.050 (0 %) |"


def test_the_push_t_readme_tables_are_the_committed_results():
    """Every row of a Push T comparison table ("| Method | training seeds | ...") in
    experiments/pusht/README.md and the top-level README.md is a row printed by
    `python experiments/condensed_table.py experiments/pusht/results.json`: a README number that is
    not in the committed results fails here."""
    results = json.loads((ROOT / "experiments/pusht/results.json").read_text())
    table = condensed(results).splitlines()
    header, rows = table[0], set(table[2:])
    checked = 0
    for name in ("experiments/pusht/README.md", "README.md"):
        lines = (ROOT / name).read_text().splitlines()
        starts = [i for i, line in enumerate(lines) if line == header]
        assert starts, f"{name} has no Push T comparison table ({header})"
        for i in starts:
            j = i + 2
            while j < len(lines) and lines[j].startswith("|"):
                assert lines[j] in rows, f"{name}:{j + 1} is not in experiments/pusht/results.json:\n{lines[j]}"
                checked += 1
                j += 1
    assert checked >= len(rows)
