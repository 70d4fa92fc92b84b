"""Demonstration datasets in LeRobot format (read and written with the ``lerobot`` package).

* :func:`load_demos` -> :class:`Demos` (padded tensors, lengths, mask, fps), from any
  dataset that follows :mod:`heli_torch.data.schema`, whoever wrote it;
* :func:`write_dataset` (demonstrations), :func:`write_trajectory` (one learned
  trajectory with extra features such as the bias beta);
* :func:`write_ground_truth` / :func:`read_ground_truth`: the sidecar of simulated
  datasets, for scoring only;
* :class:`DatasetError`: schema violations, naming root, episode, frame and what was expected.

lerobot is imported on first read/write, not here; every read/write prints nothing.
"""

from __future__ import annotations

from . import schema as schema
from .io import (
    DatasetError as DatasetError,
    Demos as Demos,
    load_demos as load_demos,
    read_ground_truth as read_ground_truth,
    truth_paths as truth_paths,
    write_dataset as write_dataset,
    write_ground_truth as write_ground_truth,
    write_trajectory as write_trajectory,
)
from .quiet import quiet as quiet

__all__ = [
    "schema", "quiet", "DatasetError", "Demos", "load_demos", "write_dataset", "write_trajectory",
    "write_ground_truth", "read_ground_truth", "truth_paths",
]  # fmt: skip
