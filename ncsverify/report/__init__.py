"""HTML reports of campaign results: one self-contained file per campaign.

Public API: :func:`render_report` (one results folder), :func:`render_comparison` (two result
sets, new failures first) and :func:`plot_run_panels` (the paper's Fig. 7/9 panels of one run).
"""

from ncsverify.report.compare import render_comparison
from ncsverify.report.figures import plot_run_panels
from ncsverify.report.render import render_report

__all__ = ["plot_run_panels", "render_comparison", "render_report"]
