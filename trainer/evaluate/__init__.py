"""Evaluation: metrics, the MNIST classifier, cal-eval and the report."""
