#!/usr/bin/env python
"""Learn the intended trajectory from several demonstrations (Coates, Abbeel & Ng 2008).

    python train.py                                   # flies 5 flip demos, learns from them
    python train.py dataset.root=DIR out_dir=DIR      # any dataset in the heli_torch schema

Configuration: conf/train.yaml (Hydra). Outputs: see heli_torch/workflows/train.py.
"""

import os
from pathlib import Path

import hydra
from omegaconf import DictConfig

HERE = Path(__file__).resolve().parent
os.environ.setdefault("HELI_TORCH_ROOT", str(HERE))

from heli_torch.workflows.config import register  # noqa: E402  (the schemas conf/*.yaml name)

register()


@hydra.main(config_path="conf", config_name="train", version_base=None)
def main(cfg: DictConfig) -> None:
    from heli_torch.workflows.common import hydra_command
    from heli_torch.workflows.train import load_prior_sets, run_train

    def prepare(d: dict) -> None:
        d["priors_library"] = load_prior_sets(HERE / "conf" / "prior_sets")

    hydra_command(cfg, run_train, prepare=prepare)


if __name__ == "__main__":
    import sys

    from heli_torch.workflows.common import preflight

    if preflight(HERE / "conf", "train", sys.argv[1:]):
        sys.exit(2)
    main()
