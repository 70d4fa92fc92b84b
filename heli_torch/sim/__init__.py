"""The simulator: the stand-in for the real helicopter (batched torch physics).

``HeliSim`` flies ``B`` helicopters at once; ``SimConfig`` switches the physical
effects the crude model lacks; ``HeliEnv`` (gymnasium id ``"HeliTorch-v0"``) wraps
one helicopter, ``HeliVectorEnv`` (its vector entry point) a batch. The simulator
shares conventions (:mod:`heli_torch.state`) with the dynamics models, never their
physics code.
"""

from .config import SimConfig as SimConfig
from .simulator import HeliSim as HeliSim, TrimResult as TrimResult

__all__ = ["SimConfig", "HeliSim", "TrimResult", "HeliEnv"]


def __getattr__(name: str):
    if name == "HeliEnv":
        from .env import HeliEnv

        return HeliEnv
    raise AttributeError(f"module 'heli_torch.sim' has no attribute {name!r}")


def _register() -> None:
    """Register ``HeliTorch-v0`` with gymnasium (idempotent; skipped without gymnasium)."""
    try:
        import gymnasium
    except ImportError:  # pragma: no cover
        return
    if "HeliTorch-v0" not in gymnasium.registry:
        gymnasium.register(id="HeliTorch-v0", entry_point="heli_torch.sim.env:HeliEnv",
                           vector_entry_point="heli_torch.sim.vector_env:HeliVectorEnv")


_register()
