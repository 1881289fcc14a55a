"""`dmil report` on the suites beyond Meta-world and Kitchen (Panda9: one table per suite), from the committed
results: `--means-only` leaves a repeated method's mean row only, as it does for the Meta-world and Kitchen tables."""

from __future__ import annotations

import copy
import json
from pathlib import Path

from dmil_deploy.cli import main
from dmil_deploy.eval.report import load_results, tables

PANDA = Path(__file__).parent.parent / "docs" / "results" / "panda9-dmil.json"


def two_draws(tmp_path: Path) -> Path:
    """The committed Panda9 DMIL result, and a copy of it evaluated at demonstration draw 1, in one folder."""
    draw0 = json.loads(PANDA.read_text())
    draw1 = copy.deepcopy(draw0)
    draw1["eval_config"]["draw"] = 1
    for row in draw1["per_task"]:
        row["success"] = 1.0
    for name, result in (("panda9-dmil.json", draw0), ("panda9-dmil-draw1.json", draw1)):
        (tmp_path / name).write_text(json.dumps(result))
    return tmp_path


def test_means_only_leaves_the_panda_table_its_mean_row(tmp_path) -> None:
    results = load_results([str(two_draws(tmp_path))])
    full = tables(results).splitlines()
    assert any(line.startswith("| DMIL (demo draw 1) |") for line in full), full
    mean = [line for line in full if line.startswith("| DMIL, mean over demo draws 0, 1 |")]
    assert len(full) == 5 and len(mean) == 1 and "Panda9 meta-train" in full[0], full
    assert tables(results, means_only=True).splitlines() == [*full[:2], *mean]


def test_dmil_report_means_only_on_the_command_line(tmp_path, capsys) -> None:
    folder = two_draws(tmp_path)
    assert main(["report", "--means-only", str(folder)]) == 0
    printed = capsys.readouterr().out
    assert "mean over demo draws 0, 1" in printed and "(demo draw 1)" not in printed and "| DMIL |" not in printed


def test_a_row_names_the_training_options_beyond_the_recipe() -> None:
    """Two runs that differ only in an option (here --randomize-untouched) get two labels, not one."""
    import json
    from pathlib import Path

    from dmil_deploy.eval.report.labels import method_name

    final = Path(__file__).parent.parent / "docs" / "results" / "kitchen" / "final"
    plain, randomised = (json.loads((final / f"Kitchen-TopBurner-{m}-draw0.json").read_text())
                         for m in ("dmil", "dmil-untouched"))  # fmt: skip
    assert "untouched randomised" in method_name(randomised) and "untouched" not in method_name(plain)
    cfg = dict(plain["train_config"], future_horizon=10, inner_demos=1, inner_generate=8)
    assert "1 inner demo(s), 8 generated inner, future H=10" in method_name(dict(plain, train_config=cfg))
