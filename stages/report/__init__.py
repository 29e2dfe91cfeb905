"""Report: deviation of the merged cloud from the reference (CAD mesh or reference scan)."""

from cellscan.stages.report.stage import ReportSettings, ReportSummary, report

__all__ = ["ReportSettings", "ReportSummary", "report"]
