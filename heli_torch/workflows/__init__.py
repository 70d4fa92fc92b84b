"""Workflows behind the commands (train, eval, diagnose): they compose the library's
layers from plain-dict configuration. The entry points (``train.py``, ``eval.py``,
``diagnose.py``) turn Hydra config into these dicts; nothing here imports Hydra."""
