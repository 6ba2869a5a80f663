"""mv-table: Table I from hand-made evaluated run folders, with the paper's row beside."""

import csv
import json

from mv_maniskill.cli.evaluate import wilson_interval
from mv_maniskill.cli.table import main

HEADER = "views,num_views,episodes,success,stderr,wilson_low,wilson_high\n"


def fake_run(path, encoder, cells):
    """A run folder as mv-train and mv-eval leave it, with the cells given as {subset: (successes, n)}."""
    path.mkdir()
    (path / "config.json").write_text(json.dumps({"task": "MVInsertion-v1", "encoder": encoder}))
    lines = [HEADER]
    for views, (k, n) in cells.items():
        lo, hi = wilson_interval(k, n)
        lines.append(f"{views},{views.count('+') + 1},{n},{k / n},0,{lo},{hi}\n")
    (path / "eval_subsets.csv").write_text("".join(lines))


def test_table_of_two_runs_gives_the_known_cells(tmp_path, capsys):
    fake_run(tmp_path / "a", "mv_towers", {"shoulder+left+right": (58, 100), "left": (0, 100)})
    fake_run(tmp_path / "b", "mv_dropout", {"shoulder+left+right": (87, 100), "shoulder+right": (83, 100)})
    out = tmp_path / "table"
    assert main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    # 58/100: Wilson 48.2-67.2 worked by hand (centre 0.5770, half-width 0.0950)
    assert "| mv_towers | 58.0 (48.2–67.2) | – | – | – | – | 0.0 (0.0–3.7) | – |" in text
    assert "| mv_dropout | 87.0 (79.0–92.2) | – | 83.0 (74.5–89.1) | – | – | – | – |" in text
    assert "| paper: MV_Dropout (4M updates) | 86.86 | 68 | 83 | 70 | 32.14 | 34.29 | 14.57 |" in text
    rows = list(csv.DictReader((out / "table.csv").open()))
    ours = [(r["row"], r["views"], float(r["success"])) for r in rows if not r["row"].startswith("paper")]
    assert ours == [
        ("mv_towers", "shoulder+left+right", 0.58),
        ("mv_towers", "left", 0.0),
        ("mv_dropout", "shoulder+left+right", 0.87),
        ("mv_dropout", "shoulder+right", 0.83),
    ]
    assert (out / "table.md").read_text() in text
    assert (out / "table.png").stat().st_size > 5000


def test_table_errors_are_one_line(tmp_path, capsys):
    fake_run(tmp_path / "a", "mv_towers", {"left": (1, 2)})
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "config.json").write_text(
        json.dumps({"task": "MVInsertion-v1", "encoder": "mv_towers"})
    )
    assert main([str(tmp_path / "a"), str(tmp_path / "b")]) == 2
    assert (
        capsys.readouterr().err.strip()
        == f"mv-table: error: {tmp_path / 'b'} holds no eval_subsets.csv; evaluate it first: mv-eval --run {tmp_path / 'b'}"
    )
    fake_run(tmp_path / "c", "mv_towers", {"left": (1, 2)})
    (tmp_path / "c" / "config.json").write_text(
        json.dumps({"task": "MVStackLarge-v1", "encoder": "mv_towers"})
    )
    assert main([str(tmp_path / "a"), str(tmp_path / "c")]) == 2
    assert "several tasks (MVInsertion-v1, MVStackLarge-v1)" in capsys.readouterr().err
    # two runs of one encoder are told apart by their folder names
    fake_run(tmp_path / "d", "mv_towers", {"left": (2, 2)})
    assert main([str(tmp_path / "a"), str(tmp_path / "d"), "--out", str(tmp_path / "t"), "--no-paper"]) == 0
    text = capsys.readouterr().out
    assert "| mv_towers (a) |" in text and "| mv_towers (d) |" in text and "paper" not in text
