"""Train a learned NCPA estimator in simulation on the optical model of a system
(:mod:`po4ncpa_cli.estimation.learned`, ``conf/estimator.yaml``), for ``agent=phase_diversity
agent.estimator=<file>``.

    python -m po4ncpa_cli.tools.train_estimator coronagraph=vvc --out outputs/estimators/vvc.pt
    python -m po4ncpa_cli.tools.train_estimator coronagraph=svc estimator.samples=20000 --out svc.pt

The overrides are those of the system (``coronagraph=``, ``telescope=``, ``camera.*``, ...) and of the
``estimator`` section. One line per epoch; the file holds the weights, the model system's config, the
settings and the training's curves (validation error per aberration scale).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Optional, Sequence

import torch
from omegaconf import OmegaConf

from ..config import compose
from ..config.sections import section
from ..errors import ConfigError, UserError
from ..estimation.learned import EstimatorSettings
from ..estimation.training import train_estimator
from ..io.files import atomic_path
from ..ncpa.screens import STREAM_PRIOR
from ..ncpa.statistics import estimate_mode_std
from ..optics.model import OpticalModel
from ..optics.system import OpticalSystem


def build_and_train(cfg, log=print):
    """The estimator of the composed ``conf/estimator.yaml`` config ``cfg`` (its system and its
    ``estimator`` section), trained with the config's seed."""
    st = EstimatorSettings.from_config(cfg.estimator, "estimator")
    optics = OpticalSystem.from_config(cfg)
    model = OpticalModel(optics, n_extra=st.extra_modes, field="exact")
    ncpa = section(cfg, "ncpa")
    # The per-mode NCPA RMS of the phase-diversity controller's prior (its stream, its screens)
    std = estimate_mode_std(optics, ncpa, st.prior_screens, int(cfg.seed), modes=model.modes, stream=STREAM_PRIOR)
    system = OmegaConf.to_container(cfg, resolve=True)
    system.pop("estimator", None)
    return train_estimator(model, std * model.phase_per_m, float(ncpa.r0_m), st, int(cfg.seed), system=system, log=log)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="system and estimator.* overrides (Hydra syntax)")
    parser.add_argument("--out", required=True, help="the estimator file to write (.pt)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        cfg = compose("estimator", [*args.overrides, "sim.engine=torch"],
                      extra_checks=EstimatorSettings.checks("estimator"))
        t0 = time.perf_counter()
        est = build_and_train(cfg)
        with atomic_path(args.out) as tmp:
            est.save(tmp)
    except (ConfigError, UserError) as exc:
        print(f"train_estimator: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"train_estimator: error: {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    err = est.meta["curves"][-1]["validation"]
    print(f"train_estimator: wrote {args.out} ({time.perf_counter() - t0:.0f} s); validation relative error "
          f"{err['all']:.3f}, by scale {err['by_scale']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
