"""Reproducing the paper's findings: linear analysis, closed-loop experiments, metrics, the paper's claims."""
