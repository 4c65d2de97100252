"""Reporting: statistics (``scpipeline.report.stats``) for the paper's Table 3 and Figs 12-14."""
