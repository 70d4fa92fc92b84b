"""TensorBoard logging of trajectory learning (scalars per EM iteration, figures at the end)."""

from __future__ import annotations

from pathlib import Path

from torch import Tensor

__all__ = ["TrainingLogger"]


class TrainingLogger:
    """Thin wrapper over ``torch.utils.tensorboard.SummaryWriter``.

    Scalars: ``em/objective``, ``em/loglik``, ``em/tau_changed``, ``noise/obs_*``.
    Figures (``log_final``): ``alignment/{position,attitude,controls}`` (each demo before
    and after alignment against the learned trajectory), ``paths`` (Fig. 4a, b),
    ``bias`` (Fig. 4c, d: the six acceleration axes), ``alignment/tau`` (the alignment paths),
    ``em/objective_curve``.
    """

    def __init__(self, log_dir: str | Path):
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(log_dir)
        self.writer = SummaryWriter(str(self.log_dir))

    def log_iteration(self, it: int, record: dict) -> None:
        w = self.writer
        w.add_scalar("em/objective", record["objective"], it)
        w.add_scalar("em/loglik", record["loglik"], it)
        w.add_scalar("em/tau_changed", record["tau_changed"], it)
        if "sigma_y" in record:
            sy = record["sigma_y"]
            for name, sl in (("pos", slice(0, 3)), ("vel", slice(3, 6)), ("att", slice(6, 9)), ("rate", slice(9, 12)), ("ctrl", slice(12, 16))):
                w.add_scalar(f"noise/obs_{name}", float(sy[sl].mean()), it)

    def log_final(self, demos, learned, tau_before: Tensor, step: int = 0) -> None:
        from . import figures as F

        st, ac, L = demos.state.cpu(), demos.action.cpu(), demos.lengths.cpu()
        ls, la = learned.state.detach().cpu(), learned.action.detach().cpu()
        tb, ta = tau_before.cpu(), learned.tau.cpu()
        w = self.writer
        for what in ("position", "attitude", "controls"):
            w.add_figure(f"alignment/{what}", F.demos_vs_learned(st, ac, L, tb, ta, ls, la, learned.dt, what), step)
        w.add_figure("paths", F.path_plots(st, L, ls), step)
        w.add_figure("bias", F.bias_plots(learned.observed_bias.cpu(), L, tb, ta, learned.bias.detach().cpu(), learned.dt), step)
        w.add_figure("alignment/tau", F.alignment_paths(ta, L, ls.shape[0]), step)
        w.add_figure("em/objective_curve", F.objective_plot(learned.objective), step)
        w.flush()

    def close(self) -> None:
        self.writer.close()
