"""The Learn stage: the paper's fusion CNNs, training jobs, evaluation, reports and export.

Everything here imports torch; the web process must only reach it through job processes
(:mod:`server.jobs`), never by import.
"""
