"""`dmil report`: result JSON files -> the paper's Table 1 layout in Markdown, and the other tables. By concern:
paper.py (the published numbers), labels.py (row labels and order), cells.py (result files and cells), repeats.py
(means over seeds and draws), tables.py (the tables). The names below are the package's interface."""

from __future__ import annotations

from dmil_deploy.eval.report.cells import cell, cell_stats, first_episodes, load_results, split_rows, value
from dmil_deploy.eval.report.labels import ORDER, adapt_overrides, method_name, row_order, schedule_of, unique_names
from dmil_deploy.eval.report.paper import COLUMNS, FIST_KITCHEN, KITCHEN_SPLITS, PAPER, PAPER_KITCHEN
from dmil_deploy.eval.report.repeats import repeat_cell, repeat_rows, repeated
from dmil_deploy.eval.report.tables import (
    difference_table,
    heldout_table,
    kitchen_table,
    per_task_table,
    runs_table,
    table,
    tables,
)

__all__ = [
    "COLUMNS", "FIST_KITCHEN", "KITCHEN_SPLITS", "ORDER", "PAPER", "PAPER_KITCHEN", "adapt_overrides", "cell",
    "cell_stats", "difference_table", "first_episodes", "heldout_table", "kitchen_table", "load_results",
    "method_name", "per_task_table", "repeat_cell", "repeat_rows", "repeated", "row_order", "runs_table",
    "schedule_of", "split_rows", "table", "tables", "unique_names", "value",
]  # fmt: skip
