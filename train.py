#!/usr/bin/env python
"""Learn the intended trajectory from several demonstrations (Coates, Abbeel & Ng 2008).

    python train.py                                   # flies 5 flip demos, learns from them
    python train.py dataset.root=DIR out_dir=DIR      # any dataset in the heli_torch schema

Configuration: conf/train.yaml (Hydra). Outputs: see heli_torch/workflows/train.py.
"""

import os
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

HERE = Path(__file__).resolve().parent
os.environ.setdefault("HELI_TORCH_ROOT", str(HERE))


@hydra.main(config_path="conf", config_name="train", version_base=None)
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from heli_torch.workflows.common import run_cli, set_threads
    from heli_torch.workflows.train import load_prior_sets, run_train

    import logging

    logging.getLogger("matplotlib").setLevel(logging.WARNING)
    d = OmegaConf.to_container(cfg, resolve=True)
    if d.get("out_dir") is None:
        d["out_dir"] = str(Path(HydraConfig.get().runtime.output_dir) / "run")
    d["priors_library"] = load_prior_sets(HERE / "conf" / "prior_sets")
    set_threads(d.get("threads"))
    rc = run_cli(lambda: run_train(d))
    if rc:
        sys.exit(rc)


if __name__ == "__main__":
    main()
