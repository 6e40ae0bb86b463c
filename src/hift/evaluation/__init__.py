"""Evaluation: benchmarks, metrics and conventions, reports, plots.

``conventions`` (OPE metrics under the hift / pysot / got10k rules), ``benchmarks`` (readers, one
interface), ``results`` (pysot-format result and time files), ``experiment`` (``hift test``),
``report`` (``hift eval`` tables and JSON), ``plots`` (success / precision figures), ``tables/``
(frame ranges and attributes shipped as package data).
"""
