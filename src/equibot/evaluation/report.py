"""Results files of an evaluation: ``results.json``, ``results.md`` and ``results.png``.

``results`` is ``{method: {setup: cell}}`` with cells from :func:`equibot.evaluation.stats.summarize`
(``mean``, ``std`` (ddof=0), ``success_rate``, ``n``, ``success_ci95``, ``mean_ci95``). The figure
is a grouped bar chart like the paper's Fig. 4: one group per setup (Original, R, S, P, R+S+P in
that order when present, then any others), one bar per method (fixed colours), std error bars.

:func:`write_data_efficiency_results` writes the same three files for the data-efficiency
experiment (``{task: {method: {num_demos: cell}}}``, a figure like the paper's Fig. 5).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable

from ..envs.ood import PAPER_SETUPS, SETUP_LABELS
from ..io import atomic_target, atomic_write_text

__all__ = [
    "write_results",
    "write_data_efficiency_results",
    "write_task_grid_figure",
    "method_display_name",
    "setup_display_name",
    "order_setups",
    "order_methods",
    "METHOD_NAMES",
    "SETUP_NAMES",
    "METHOD_COLORS",
    "SETUP_ORDER",
]

#: The paper's names for the methods of ``equibot.tasks.METHODS`` (docs/methods.md defines each).
METHOD_NAMES = {
    "equibot": "EquiBot", "dp": "DP", "dp_aug": "DP+Aug",
    "equivact": "EquivAct", "equivact_diffusion": "EquivAct + diffusion (Ha 1)",
    "equivact_diffusion_h16": "EquivAct + diffusion (Ho 2, Hp 16, Ha 8)",
    "dp3": "DP3", "dp3_aug": "DP3+Aug", "equibot_dp3": "DP3 w/ Equivariance",
    "equibot_no_rot": "EquiBot w/o rotation", "equibot_no_trans": "EquiBot w/o translation",
    "equibot_no_scale": "EquiBot w/o scale",
}
SETUP_NAMES = SETUP_LABELS
#: Fixed method colours (EquiBot orange-red, DP blue, DP+Aug green), so figures are comparable.
METHOD_COLORS = {"equibot": "#d6502b", "dp": "#3b75af", "dp_aug": "#519e3e"}
_EXTRA_COLORS = ["#8d69b8", "#84584e", "#d57dbe", "#7f7f7f", "#bcbd22", "#17becf"]
SETUP_ORDER = list(PAPER_SETUPS)
METHOD_ORDER = ["equibot", "dp", "dp_aug"]
_CELL_KEYS = ("mean", "std", "success_rate", "n")


def method_display_name(method: str) -> str:
    return METHOD_NAMES.get(method, method)


def setup_display_name(setup: str) -> str:
    return SETUP_NAMES.get(setup, setup)


def _ordered(keys: Iterable[str], preferred: list[str]) -> list[str]:
    keys = list(dict.fromkeys(keys))
    return [k for k in preferred if k in keys] + [k for k in keys if k not in preferred]


def order_setups(setups: Iterable[str]) -> list[str]:
    """original, R, S, P, RSP first (those present), then the others in their given order."""
    return _ordered(setups, SETUP_ORDER)


def order_methods(methods: Iterable[str]) -> list[str]:
    """equibot, dp, dp_aug first (those present), then the others in their given order."""
    return _ordered(methods, METHOD_ORDER)


def _check(results: dict) -> None:
    if not isinstance(results, dict) or not results:
        raise ValueError("results must be a non-empty {method: {setup: cell}} dict")
    for m, row in results.items():
        if not isinstance(row, dict):
            raise ValueError(f"results[{m!r}] must be a {{setup: cell}} dict, got {type(row).__name__}")
        for s, cell in row.items():
            missing = [k for k in _CELL_KEYS if k not in cell]
            if missing:
                raise ValueError(f"results[{m!r}][{s!r}] lacks {missing}; build cells with equibot.evaluation.stats.summarize")


def _table(results: dict, methods: list[str], setups: list[str], cell_text) -> list[str]:
    """Markdown rows: a header of setups, then one row per method with ``cell_text(cell)`` ("—" where absent)."""
    lines = ["| Method | " + " | ".join(setup_display_name(s) for s in setups) + " |", "|---|" + "---|" * len(setups)]
    for m in methods:
        cells = ["—" if results[m].get(s) is None else cell_text(results[m][s]) for s in setups]
        lines.append(f"| {method_display_name(m)} | " + " | ".join(cells) + " |")
    return lines


def _episodes_text(c: dict, show_n: bool) -> str:
    """A cell over episodes: "mean ± std (success %)" and, if ``show_n``, its n."""
    text = f"{c['mean']:.3f} ± {c['std']:.3f} ({100 * c['success_rate']:.0f} %)"
    return text + f" n={int(c['n'])}" if show_n else text


def _seeds_text(c: dict) -> str:
    """A cell over training seeds: "seed mean ± seed std [each seed's mean]"."""
    if "train_seeds" not in c:
        return "—"
    per = ", ".join(f"{v['mean']:.3f}" for v in c["train_seeds"].values())
    return f"{c['seed_mean']:.3f} ± {c['seed_std']:.3f} [{per}]"


def _markdown(results: dict, methods: list[str], setups: list[str], title: str, task_key: str | None) -> str:
    ns = {int(cell["n"]) for row in results.values() for cell in row.values()}
    uniform_n = len(ns) == 1
    lines = [f"# {title}", ""]
    if task_key:
        lines += [f"Task: `{task_key}`", ""]
    lines += _table(results, methods, setups, lambda c: _episodes_text(c, show_n=not uniform_n))
    lines.append("")
    n_text = f"n = {ns.pop()} episodes per cell" if uniform_n else "n = episodes per cell as shown"
    lines.append(
        f"Cells: mean ± std of the episode score (population std, ddof=0) and the success rate; {n_text} "
        "(pooled over training seeds × checkpoints × episodes). 95 % intervals are in results.json."
    )
    lines.append("")
    multi = [m for m in methods if any(len(c.get("train_seeds", {})) > 1 for c in results[m].values())]
    if multi:
        lines += ["Across training seeds: mean ± std of the per-seed mean scores (population std), and each seed's mean.", ""]
        lines += _table(results, multi, setups, _seeds_text)
        lines.append("")
    return "\n".join(lines)


def _draw_bars(ax, results: dict, methods: list[str], setups: list[str], title: str) -> None:
    """One task's bars on ``ax``: a group per setup, a bar (mean, std whisker) per method."""
    width = 0.8 / max(1, len(methods))
    extra = iter(_EXTRA_COLORS * 4)
    for i, m in enumerate(methods):
        xs, means, stds = [], [], []
        for j, s in enumerate(setups):
            c = results[m].get(s)
            if c is not None:
                xs.append(j + (i - (len(methods) - 1) / 2) * width)
                means.append(float(c["mean"]))
                stds.append(float(c["std"]))
        color = METHOD_COLORS.get(m) or next(extra)
        ax.bar(xs, means, width=width * 0.95, yerr=stds, capsize=2.5, color=color, label=method_display_name(m),
               error_kw={"elinewidth": 0.8, "ecolor": "#333333"})
    ax.set_xticks(range(len(setups)))
    ax.set_xticklabels([setup_display_name(s) for s in setups])
    ax.set_ylim(0.0, max(1.05, ax.get_ylim()[1]))
    ax.set_title(title)
    ax.spines[["top", "right"]].set_visible(False)


def _new_figure(width: float, height: float):
    # The Agg canvas directly: no pyplot, no global backend switch, works headless.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=150)
    FigureCanvasAgg(fig)
    return fig


def _save_figure(fig, path: Path) -> None:
    fig.tight_layout()
    with atomic_target(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")


def _plot(results: dict, methods: list[str], setups: list[str], title: str, path: Path) -> None:
    fig = _new_figure(max(4.0, 1.3 * len(setups) + 1.5), 3.4)
    ax = fig.add_subplot(1, 1, 1)
    _draw_bars(ax, results, methods, setups, title)
    ax.set_ylabel("score")
    ax.legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    _save_figure(fig, path)


def write_task_grid_figure(task_results: dict, path: Path, title: str = "") -> None:
    """One panel per task, side by side, like the paper's Fig. 4 (``results.png`` of each task, combined).

    Args:
        task_results: ``{task: {method: {setup: cell}}}``, each value as :func:`write_results` takes it
            (e.g. the tasks' ``results.json`` files read back).
        path: the PNG, written atomically.
        title: the figure's super-title.
    """
    if not task_results:
        raise ValueError("task_results is empty: pass {task: {method: {setup: cell}}}")
    for results in task_results.values():
        _check(results)
    # dict.fromkeys, not a set: methods and setups outside the known orders keep a reproducible order
    methods = order_methods(dict.fromkeys(m for r in task_results.values() for m in r))
    setups = order_setups(dict.fromkeys(s for r in task_results.values() for row in r.values() for s in row))
    fig = _new_figure(max(3.5, 0.9 * len(setups) + 0.6) * len(task_results), 3.2)
    axes = [fig.add_subplot(1, len(task_results), i + 1) for i in range(len(task_results))]
    for ax, (task, results) in zip(axes, task_results.items()):
        _draw_bars(ax, {m: results.get(m, {}) for m in methods}, methods, setups, task)
    axes[0].set_ylabel("score")
    axes[-1].legend(frameon=False, fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    if title:
        fig.suptitle(title, fontsize=10)
    _save_figure(fig, path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if hasattr(x, "item") and callable(x.item):  # numpy scalars
        return x.item()
    return x


def write_results(results: dict, out_dir: Path, title: str, task_key: str | None = None) -> str:
    """Write ``results.json``, ``results.md`` and ``results.png`` into ``out_dir``; return the markdown.

    Args:
        results: ``{method: {setup: cell}}``, cells from :func:`~equibot.evaluation.stats.summarize`.
            ``results.json`` holds exactly this nesting (each cell: ``mean``, ``std``,
            ``success_rate``, ``n``, ``success_ci95``, ``mean_ci95``).
        out_dir: created if needed; every file is written atomically.
        title: the table heading and the figure title.
        task_key: the task name, shown in the markdown and appended to the figure title.
    """
    _check(results)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = order_methods(results)
    setups = order_setups(s for row in results.values() for s in row)
    atomic_write_text(out_dir / "results.json", json.dumps(_jsonable(results), indent=2) + "\n")
    md = _markdown(results, methods, setups, title, task_key)
    atomic_write_text(out_dir / "results.md", md)
    _plot(results, methods, setups, f"{title} ({task_key})" if task_key else title, out_dir / "results.png")
    return md


# ------------------------------------------------------------------------------------------
# The data-efficiency experiment: {task: {method: {num_demos: cell}}}
# ------------------------------------------------------------------------------------------


def _check_data_efficiency(results: dict) -> None:
    if not isinstance(results, dict) or not results:
        raise ValueError("results must be a non-empty {task: {method: {num_demos: cell}}} dict")
    for task, by_method in results.items():
        if not isinstance(by_method, dict) or not by_method:
            raise ValueError(f"results[{task!r}] must be a non-empty {{method: {{num_demos: cell}}}} dict")
        _check(by_method)
        for m, row in by_method.items():
            for k in row:
                if not str(k).isdigit():
                    raise ValueError(f"results[{task!r}][{m!r}] keys must be demonstration counts like '25', got {k!r}")


def _demo_counts(by_method: dict) -> list[str]:
    return sorted({str(k) for row in by_method.values() for k in row}, key=int)


def write_data_efficiency_results(results: dict, out_dir: Path, title: str, notes: str = "") -> str:
    """Write the data-efficiency experiment's ``results.json``, ``results.md`` and ``results.png``.

    Args:
        results: ``{task: {method: {"25": cell, "50": cell, ...}}}`` (demonstration counts as
            strings), cells from :func:`~equibot.evaluation.stats.summarize`.
        out_dir: created if needed; every file is written atomically.
        title: the markdown heading and the figure's title.
        notes: markdown appended to ``results.md`` (e.g. a table of offline metrics).

    The figure is like the paper's Fig. 5: one panel per task, success rate against the number of
    demonstrations, one line per method, with the Wilson 95 % interval as error bars.
    """
    _check_data_efficiency(results)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = {t: {m: {str(k): c for k, c in row.items()} for m, row in bm.items()} for t, bm in results.items()}
    atomic_write_text(out_dir / "results.json", json.dumps(_jsonable(results), indent=2) + "\n")

    lines = [f"# {title}", ""]
    for task, by_method in results.items():
        counts = _demo_counts(by_method)
        lines += [f"## `{task}`", "", "| Method | " + " | ".join(f"{k} demos" for k in counts) + " |",
                  "|---|" + "---|" * len(counts)]
        for m in order_methods(by_method):
            cells = []
            for k in counts:
                c = by_method[m].get(k)
                if c is None:
                    cells.append("—")
                    continue
                lo, hi = c.get("success_ci95", (float("nan"), float("nan")))
                cells.append(f"{100 * c['success_rate']:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] (n={int(c['n'])})")
            lines.append(f"| {method_display_name(m)} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["Cells: success rate with its Wilson 95 % interval and the number of evaluation episodes "
              "(pooled over training seeds × checkpoints × episodes).", ""]
    md = "\n".join(lines) + ("\n" + notes.rstrip() + "\n" if notes else "")
    atomic_write_text(out_dir / "results.md", md)

    tasks = list(results)
    fig = _new_figure(3.4 * len(tasks) + 1.2, 3.2)
    # one colour per method across panels, and one legend for every method of any panel (a
    # partial report may have a method in one panel only)
    extra = iter(_EXTRA_COLORS * 4)
    all_methods = order_methods(dict.fromkeys(m for bm in results.values() for m in bm))
    colors = {m: METHOD_COLORS.get(m) or next(extra) for m in all_methods}
    # every panel on the same x axis (all counts of any task), so that a partial panel lines up
    all_counts = sorted({int(k) for bm in results.values() for row in bm.values() for k in row})
    span = max(all_counts) - min(all_counts) or max(all_counts)
    for i, task in enumerate(tasks):
        ax = fig.add_subplot(1, len(tasks), i + 1)
        by_method = results[task]
        methods = order_methods(by_method)
        # methods side by side around each count (1.5 % of the range apart) so equal values stay visible
        dodge = 0.015 * span
        for j, m in enumerate(methods):
            ks = sorted(by_method[m], key=int)
            xs = [int(k) + (j - (len(methods) - 1) / 2) * dodge for k in ks]
            ys = [100 * by_method[m][k]["success_rate"] for k in ks]
            ci = [by_method[m][k].get("success_ci95", (y / 100, y / 100)) for k, y in zip(ks, ys)]
            yerr = [[y - 100 * lo for y, (lo, _) in zip(ys, ci)], [100 * hi - y for y, (_, hi) in zip(ys, ci)]]
            ax.errorbar(xs, ys, yerr=yerr, marker="o", capsize=3, color=colors[m], label=method_display_name(m))
        ax.set_xticks(all_counts)
        ax.set_xlim(min(all_counts) - 0.08 * span, max(all_counts) + 0.08 * span)
        ax.set_xlabel("demonstrations")
        ax.set_ylabel("success rate (%)")
        ax.set_ylim(-5, 105)
        ax.set_title(task)
        ax.spines[["top", "right"]].set_visible(False)
    handles = {}
    for ax in fig.axes:
        for h, label in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(label, h)
    labels = [method_display_name(m) for m in all_methods if method_display_name(m) in handles]
    fig.axes[-1].legend([handles[x] for x in labels], labels, frameon=False, fontsize=8, loc="upper left",
                        bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(title, fontsize=9)
    _save_figure(fig, out_dir / "results.png")
    return md
