"""Measuring a map on frames with ground truth: the query run and its records
(``evaluator``), the metrics and their definitions (``metrics``), the report folder
with summary, trajectory and plots (``report``) and match drawings (``draw``)."""
