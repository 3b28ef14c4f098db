"""Headless inspection: plots, HTML reports, PLY export, Rerun recordings."""
