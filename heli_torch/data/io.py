"""Dataset I/O in one import: read (:mod:`.reader`), write (:mod:`.writer`), sidecar (:mod:`.truth`).

Importing this module does not import lerobot (slow, ~10 s); the functions do, once.
"""

from __future__ import annotations

from .reader import Demos as Demos, load_demos as load_demos
from .truth import read_ground_truth as read_ground_truth, truth_paths as truth_paths
from .truth import write_ground_truth as write_ground_truth
from .validate import DatasetError as DatasetError
from .writer import write_dataset as write_dataset, write_trajectory as write_trajectory

__all__ = [
    "DatasetError", "Demos", "load_demos", "write_dataset", "write_trajectory",
    "write_ground_truth", "read_ground_truth", "truth_paths",
]  # fmt: skip
