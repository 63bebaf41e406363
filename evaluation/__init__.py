"""Evaluation: metrics, the evaluator over a split under a protocol, reports, accuracy regression.

Methods are known only through :mod:`artpose.registry`. Library entry points:
:func:`evaluation.evaluator.evaluate`, :func:`evaluation.report.write_report`,
:func:`evaluation.regression.check_run`, :func:`evaluation.show.render_estimate`.
"""
from __future__ import annotations

__all__ = ["evaluate", "write_report", "check_run", "render_estimate"]


def evaluate(*args, **kwargs):
    """See :func:`evaluation.evaluator.evaluate`."""
    from evaluation.evaluator import evaluate as _evaluate

    return _evaluate(*args, **kwargs)


def write_report(*args, **kwargs):
    """See :func:`evaluation.report.write_report`."""
    from evaluation.report import write_report as _write_report

    return _write_report(*args, **kwargs)


def check_run(*args, **kwargs):
    """See :func:`evaluation.regression.check_run`."""
    from evaluation.regression import check_run as _check_run

    return _check_run(*args, **kwargs)


def render_estimate(*args, **kwargs):
    """See :func:`evaluation.show.render_estimate`."""
    from evaluation.show import render_estimate as _render

    return _render(*args, **kwargs)
