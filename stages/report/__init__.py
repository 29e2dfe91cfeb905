"""Report: deviation of the merged cloud from the reference (CAD mesh or reference scan)."""

from cellscan.stages.report.stage import OUTPUTS, ReportSettings, ReportSummary, report

__all__ = ["OUTPUTS", "ReportSettings", "ReportSummary", "report"]
