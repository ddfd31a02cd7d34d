"""The report a person reads: index.html, report.md and report.json from a capture's files."""

from .run import ReportResult, write_report

__all__ = ["ReportResult", "write_report"]
