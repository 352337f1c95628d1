"""Evaluation: the paper's protocols on real data sets, baselines, tables and pictures.

``stfm eval`` (``stfm_core.evaluation.cli:main``) is the entry point; the pieces are
``readers`` (data sets), ``methods`` (matchers), ``estimators`` (RANSAC), ``protocols`` (metrics),
``runner`` (the loop), ``report`` and ``plots`` (outputs).
"""
