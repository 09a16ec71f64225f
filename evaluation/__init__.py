"""The evaluation harness (`alva eval`): labelled data sets, runs, metrics, pairwise mode, reports;
and `alva reproduce` (reproduce.py, reproduce_report.py, the paper's numbers in paper.py).

See docs/evaluation.md.
"""
