"""The evaluation harness (`alva eval`): labelled data sets, runs, metrics, pairwise mode, reports.

See docs/evaluation.md.
"""
