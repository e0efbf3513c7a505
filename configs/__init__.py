"""Experiment configs: one file per task, each defining ``CONFIG`` (a typed frozen dataclass).

Load one with :func:`wpjax.config.load_config` (by path or by name); each file's docstring
holds the command that runs it. Override any field from the command line with ``key=value``.
"""
