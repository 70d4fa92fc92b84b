"""Sim-to-real discrepancy discovery: say *why* the crude model is wrong, in physics.

Pipeline (:func:`discover`): residual accelerations of recordings against a baseline
crude model (integral equations of :mod:`heli_torch.dynamics.identify`) -> locate
(significance against an estimated noise level, per window and regime) -> explain (a
library of named candidate effects, :mod:`.terms`, chosen by block-cross-validated
forward selection with sandwich Wald tests, :mod:`.select`) -> the augmented model
(:class:`AugmentedModel`, a DynamicsModel with hidden states where needed) -> held-out
fit before and after (:mod:`.evaluate`) -> report (:func:`write_report`).

Discovery reads recordings only; :mod:`.scenarios` (simulator recordings with
concealed effects) exists for the demonstration and the benchmark.
"""

from .augmented import AugmentedModel as AugmentedModel, load_augmented as load_augmented
from .discover import REPORT_SCHEMA as REPORT_SCHEMA, Discovery as Discovery, discover as discover
from .select import SelectionOptions as SelectionOptions
from .terms import EFFECTS as EFFECTS, TERMS as TERMS, TermConsts as TermConsts

__all__ = ["discover", "Discovery", "REPORT_SCHEMA", "AugmentedModel", "load_augmented", "SelectionOptions",
           "EFFECTS", "TERMS", "TermConsts", "write_report"]  # fmt: skip


def __getattr__(name: str):
    if name == "write_report":
        from .report import write_report

        return write_report
    raise AttributeError(f"module 'heli_torch.discrepancy' has no attribute {name!r}")
