"""``mv-table``: the paper's Table I from several evaluated runs (rows = runs, columns = view subsets).

Example::

    mv-eval --run results/stack_large__mv_towers__readout_2k_ss --episodes 100 --seed 7000000
    mv-table results/stack_large__mv_towers__readout_2k_ss results/stack_large__mv_dropout__readout_2k_ss --out table

Reads each run folder's ``config.json`` and ``eval_subsets.csv`` (written by ``mv-eval``), prints a
Markdown table of success with its Wilson 95 % interval per subset, puts the paper's numbers for
the same task beside it (Table I for Insertion; the across-task figure's three-view numbers for
the stacking tasks), and writes ``table.md``, ``table.csv`` (one row per run and subset) and
``table.png`` (grouped bars with the intervals) into ``--out``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from mv_maniskill.interface import CAMERAS

TABLE_I_COLUMNS = [
    "shoulder+left+right",
    "shoulder+left",
    "shoulder+right",
    "left+right",
    "shoulder",
    "left",
    "right",
]
"""The paper's Table I columns (what :func:`subset_columns` gives for the three cameras)."""

PAPER: dict[str, dict[str, dict[str, float]]] = {
    "MVInsertion-v1": {
        "MV_Towers (4M updates)": dict(
            zip(
                TABLE_I_COLUMNS,
                [58.0, 0.43, 3.86, 0.0, 0.0, 0.0, 0.0],
            )
        ),
        "MV_Dropout (4M updates)": dict(
            zip(
                TABLE_I_COLUMNS,
                [86.86, 68.0, 83.0, 70.0, 32.14, 34.29, 14.57],
            )
        ),
        "SV_Shoulder (8M updates)": {"shoulder": 63.43},
    },
    # the stacking tasks: only the across-task figure's numbers (failure rates in the text)
    "MVStackLarge-v1": {
        "MV_Dropout (4M updates)": {"shoulder+left+right": 91.29},
        "SV_Shoulder (8M updates)": {"shoulder": 82.86},
    },
    "MVStackSmall-v1": {
        "MV_Dropout (4M updates)": {"shoulder+left+right": 84.71},
        "SV_Shoulder (8M updates)": {"shoulder": 64.57},
    },
}
"""The paper's success rates (%) by task, row and view subset (Table I and Section V-B's text)."""


@dataclass
class TableConfig:
    """Table I from evaluated run folders: success per encoder and view subset."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    """Run folders (or result folders) holding config.json and eval_subsets.csv (run mv-eval first)."""
    out: Path = Path("table")
    """Folder for table.md, table.csv and table.png."""
    paper: bool = True
    """Put the paper's numbers for the same task beside ours."""


@dataclass
class Cell:
    success: float
    low: float
    high: float
    episodes: int


def subset_columns() -> list[str]:
    """The paper's column order: all views, each pair, each single view."""
    from mv_maniskill.cli.evaluate import all_subsets

    return ["+".join(s) for s in all_subsets(tuple(CAMERAS))]


def read_run(run: Path) -> tuple[str, str, dict[str, Cell]]:
    """``(task, encoder, cells by subset)`` of an evaluated run folder. Where ``eval_subsets.csv``
    holds several rows of a subset (``mv-eval`` keeps every setting it evaluated), the cell is
    :func:`pick_row`'s."""
    from mv_maniskill.agents.run import read_config_json
    from mv_maniskill.cli.evaluate import read_rows

    csv_path = run / "eval_subsets.csv"
    cfg = read_config_json(run / "config.json", required=("task", "encoder"))
    if not csv_path.exists():
        raise FileNotFoundError(f"{run} holds no eval_subsets.csv; evaluate it first: mv-eval --run {run}")
    by_views: dict[str, list[dict[str, str]]] = {}
    for r in read_rows(csv_path):
        by_views.setdefault(r["views"], []).append(r)
    cells = {}
    for views, rows in by_views.items():
        r = pick_row(rows)
        try:
            cells[views] = Cell(
                float(r["success"]), float(r["wilson_low"]), float(r["wilson_high"]), int(r["episodes"])
            )
        except ValueError as e:
            raise ValueError(f"{csv_path} is not an mv-eval table ({e})") from None
    return cfg["task"], cfg["encoder"], cells


def pick_row(rows: list[dict[str, str]]) -> dict[str, str]:
    """The row of one subset a table shows: at the training's camera and bin noise, with the most
    episodes; the last written among equals (a run evaluated again after more training)."""

    def rank(k_r: tuple[int, dict[str, str]]) -> tuple:
        k, r = k_r
        return (
            not r.get("camera_noise") and not r.get("bin_noise"),
            int(r["episodes"]) if r["episodes"].isdigit() else 0,
            k,
        )

    return max(enumerate(rows), key=rank)[1]


def build(cfg: TableConfig) -> tuple[str, list[dict]]:
    """The Markdown table and the CSV rows."""
    if not cfg.runs:
        raise ValueError("give at least one run folder")
    runs = [(Path(r), *read_run(Path(r))) for r in cfg.runs]
    tasks = sorted({t for _, t, _, _ in runs})
    if len(tasks) > 1:
        raise ValueError(f"the runs hold several tasks ({', '.join(tasks)}); make one table per task")
    task = tasks[0]
    cols = subset_columns()
    encoders = [e for _, _, e, _ in runs]
    labels = [e if encoders.count(e) == 1 else f"{e} ({p.name})" for (p, _, e, _) in runs]
    lines = [
        f"{task}, success % (Wilson 95 %), greedy episodes per cell as evaluated",
        "",
        "| trained → evaluated | "
        + " | ".join(c.replace("shoulder", "S").replace("left", "L").replace("right", "R") for c in cols)
        + " |",
        "|---|" + "---:|" * len(cols),
    ]
    rows: list[dict] = []
    for label, (path, _, enc, cells) in zip(labels, runs):
        out = []
        for c in cols:
            cell = cells.get(c)
            if cell is None:
                out.append("–")
                continue
            out.append(f"{100 * cell.success:.1f} ({100 * cell.low:.1f}–{100 * cell.high:.1f})")
            rows.append(
                dict(
                    row=label,
                    run=str(path),
                    encoder=enc,
                    views=c,
                    episodes=cell.episodes,
                    success=cell.success,
                    wilson_low=cell.low,
                    wilson_high=cell.high,
                )
            )
        lines.append(f"| {label} | " + " | ".join(out) + " |")
    if cfg.paper and task in PAPER:
        for name, vals in PAPER[task].items():
            lines.append(
                f"| paper: {name} | " + " | ".join(f"{vals[c]:g}" if c in vals else "–" for c in cols) + " |"
            )
            rows += [dict(row=f"paper: {name}", run="", encoder="", views=c, episodes=700, success=vals[c] / 100,
                          wilson_low="", wilson_high="") for c in cols if c in vals]  # fmt: skip
    return "\n".join(lines) + "\n", rows


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Grouped bars: one group per subset, one bar per row of the table, Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mv_maniskill.data import atomic_write_figure

    cols = subset_columns()
    labels = list(dict.fromkeys(r["row"] for r in rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(cols) + 2), 3.8))
    width = 0.8 / max(1, len(labels))
    for k, label in enumerate(labels):
        mine = {r["views"]: r for r in rows if r["row"] == label}
        xs = [i for i, c in enumerate(cols) if c in mine]
        ys = [100 * float(mine[cols[i]]["success"]) for i in xs]
        err = None
        if not label.startswith("paper"):
            lo = [ys[j] - 100 * float(mine[cols[i]]["wilson_low"]) for j, i in enumerate(xs)]
            hi = [100 * float(mine[cols[i]]["wilson_high"]) - ys[j] for j, i in enumerate(xs)]
            err = np.array([lo, hi])
        ax.bar(np.array(xs) + (k - (len(labels) - 1) / 2) * width, ys, width, yerr=err, capsize=2, label=label,
               hatch="//" if label.startswith("paper") else None, alpha=0.6 if label.startswith("paper") else 1.0)  # fmt: skip
    ax.set_xticks(range(len(cols)), [c.replace("+", "\n+") for c in cols], fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    atomic_write_figure(fig, path, dpi=90)


def run(cfg: TableConfig) -> str:
    from mv_maniskill.data import FolderLock

    text, rows = build(cfg)
    with FolderLock(cfg.out):
        return _write(cfg, text, rows)


def _write(cfg: TableConfig, text: str, rows: list[dict]) -> str:
    """The table's files, as the one writer of ``cfg.out``."""
    from mv_maniskill.data import atomic_write_csv, atomic_write_text

    atomic_write_text(cfg.out / "table.md", text)
    fields = ["row", "run", "encoder", "views", "episodes", "success", "wilson_low", "wilson_high"]
    atomic_write_csv(cfg.out / "table.csv", rows, fields)
    plot(rows, cfg.out / "table.png", text.splitlines()[0])
    print(text)
    print(f"wrote {cfg.out / 'table.md'}, {cfg.out / 'table.csv'} and {cfg.out / 'table.png'}")
    return text


def main(argv: list[str] | None = None) -> int:
    from .common import run_cli

    cfg = tyro.cli(TableConfig, args=argv)
    return run_cli("mv-table", lambda: run(cfg))


if __name__ == "__main__":
    raise SystemExit(main())
