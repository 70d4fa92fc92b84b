#!/usr/bin/env python
"""Fly a learned trajectory with receding-horizon DDP in the simulator (paper section 5).

    python eval.py                                  # learns a flip first, then flies it
    python eval.py learned=DIR out_dir=DIR [compare=[crude,local]] [refits=2] [env.id=ID env.entry_point=MOD:CLS]

Configuration: conf/eval.yaml (Hydra). Outputs: see heli_torch/workflows/evaluate.py.
"""

import os
from pathlib import Path

import hydra
from omegaconf import DictConfig

HERE = Path(__file__).resolve().parent
os.environ.setdefault("HELI_TORCH_ROOT", str(HERE))

from heli_torch.workflows.config import register  # noqa: E402  (the schemas conf/*.yaml name)

register()


@hydra.main(config_path="conf", config_name="eval", version_base=None)
def main(cfg: DictConfig) -> None:
    from heli_torch.workflows.common import hydra_command
    from heli_torch.workflows.evaluate import run_eval
    from heli_torch.workflows.train import load_prior_sets

    def prepare(d: dict) -> None:
        if d.get("train") is not None:
            d["train"]["priors_library"] = load_prior_sets(HERE / "conf" / "prior_sets")

    hydra_command(cfg, run_eval, prepare=prepare)


if __name__ == "__main__":
    import sys

    from heli_torch.workflows.common import preflight

    if preflight(HERE / "conf", "eval", sys.argv[1:]):
        sys.exit(2)
    main()
