"""Data-quality reports of a build: checks with thresholds, the paper's quality table,
distributions, acceptance, the worst items with pictures, the object gallery, what changed and
integrity (:mod:`.build`), rendered into one self-contained HTML page (:mod:`.page`)."""

from .build import (FAILED, PREVIOUS, REPORTS, BuildFacts, ChecksFailed, Report, checks_markdown,
                    committed_summary, gather, keep_previous, make_report, markdown_summary, previous_of,
                    publish_staged, recipe_gate, reject_staged, report_dataset, stage_report,
                    write_report)
from .checks import CheckResult, evaluate
from .quality import markdown_table, quality_rows, rows_of

__all__ = ["FAILED", "PREVIOUS", "REPORTS", "BuildFacts", "CheckResult", "ChecksFailed", "Report",
           "checks_markdown", "committed_summary", "evaluate", "gather", "keep_previous", "publish_staged",
           "recipe_gate", "reject_staged", "report_dataset", "stage_report", "make_report", "markdown_summary", "markdown_table", "previous_of", "quality_rows",
           "rows_of", "write_report"]
