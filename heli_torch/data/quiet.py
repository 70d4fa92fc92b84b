"""Keep LeRobot and Hugging Face ``datasets`` silent while heli_torch reads or writes.

Our datasets carry no video, yet every ``LeRobotDataset`` open logs a WARNING that the
optional video decoder ``torchcodec`` is missing, ``datasets`` draws "Map: ..." progress
bars while the writer embeds (non-existent) images, and importing lerobot attaches a
stderr handler to the root logger as a side effect (a module-level ``logging.debug``
runs ``logging.basicConfig``). :func:`quiet` silences these for the duration of one
heli_torch call and restores the previous state afterwards; :func:`import_lerobot`
imports lerobot lazily (it takes ~10 s), offline, and undoes the root-handler side effect.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import warnings
from collections.abc import Iterator

# Loggers whose records below ERROR are dropped inside :func:`quiet`.
_NOISY_LOGGERS = ("lerobot", "datasets", "huggingface_hub", "libav")
# Packages whose records logged straight on the root logger (``logging.warning(...)``
# at module level in lerobot) and whose Python warnings are dropped inside :func:`quiet`.
_NOISY_PACKAGES = ("lerobot", "datasets", "huggingface_hub", "pyarrow", "av")


class _FromNoisyPackage(logging.Filter):
    """Drop sub-ERROR records emitted from files of the noisy packages."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR:
            return True
        path = record.pathname.replace("\\", "/")
        return not any(f"/{pkg}/" in path for pkg in _NOISY_PACKAGES)


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Context in which lerobot / ``datasets`` print nothing below ERROR.

    Raises logger levels to ERROR, filters the root logger, turns ``datasets``
    progress bars off and ignores Python warnings raised from those packages; all of it
    is restored on exit (progress bars only if they were on before).
    """
    levels = {name: logging.getLogger(name).level for name in _NOISY_LOGGERS}
    root_filter = _FromNoisyPackage()
    logging.getLogger().addFilter(root_filter)
    bars_were_on = None
    try:
        for name in _NOISY_LOGGERS:
            logging.getLogger(name).setLevel(logging.ERROR)
        with warnings.catch_warnings():
            for pkg in _NOISY_PACKAGES:
                warnings.filterwarnings("ignore", module=rf"{pkg}(\.|$)")
            bars_were_on = _progress_bars(False)
            yield
    finally:
        if bars_were_on:
            _progress_bars(True)
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)
        logging.getLogger().removeFilter(root_filter)


def _progress_bars(on: bool) -> bool | None:
    """Switch ``datasets`` progress bars on/off if it is imported; return whether they were on."""
    if "datasets" not in sys.modules:  # imported later inside the context: handled there
        return None
    import datasets

    was_on = not datasets.are_progress_bars_disabled()
    if on:
        datasets.enable_progress_bars()
    else:
        datasets.disable_progress_bars()
    return was_on


_LEROBOT_DATASET = None


def import_lerobot():
    """Return ``lerobot.datasets.lerobot_dataset.LeRobotDataset``, imported once, quietly.

    Sets ``HF_HUB_OFFLINE=1`` and ``HF_DATASETS_OFFLINE=1`` when they are unset (our
    datasets are local; nothing should reach for the network), and removes the handlers
    the import attached to the root logger if it had none before.
    """
    global _LEROBOT_DATASET
    if _LEROBOT_DATASET is None:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
        root = logging.getLogger()
        handlers_before = list(root.handlers)
        datasets_is_new = "datasets" not in sys.modules
        with quiet():
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            # datasets was imported just now, inside the context: silence it too, and
            # restore its import-time default afterwards.
            bars_default_on = _progress_bars(False) if datasets_is_new else None
        if bars_default_on:
            _progress_bars(True)
        for h in list(root.handlers):
            if h not in handlers_before:
                root.removeHandler(h)
        _LEROBOT_DATASET = LeRobotDataset
    return _LEROBOT_DATASET
