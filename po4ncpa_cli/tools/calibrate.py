"""How well the optical model calibrates itself from frames: DM gains, flux and (optionally) the Lyot
stop's registration of a system, fitted from simulated frames under random DM commands with a
model of the nominal system (:mod:`po4ncpa_cli.agents.calibration`).

    python -m po4ncpa_cli.tools.calibrate --nominal coronagraph=vvc \\
        --truth dm.gain=0.9 dm.gain_rms=0.05 coronagraph.lyot.rotation_deg=3 'coronagraph.lyot.shift=[0.01,0]' \\
        --registration

The true system is the nominal one plus ``--truth`` overrides. ``--episodes`` static episodes of
NCPA screens of seed ``--seed`` (episodes 1000.., not the evaluation's), ``--frames`` frames each,
the DM commanded ``--command-nm`` RMS per mode at random in every frame but the first. Prints the
fitted values beside the truth, the reduced chi-square and the wall time.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Optional, Sequence

import numpy as np

from ..agents.calibration import fit_calibration, fit_registration
from ..config import compose
from ..config.sections import section
from ..errors import ConfigError, UserError
from ..optics.model import OpticalModel
from ..optics.system import OpticalSystem
from ..sim.simulator import Simulator


def probe_frames(cfg, episodes: int, frames: int, command_nm: float, seed: int):
    """``(frames (E, T, ny, nx) photons, commands (E, T, n) metres, simulator)`` of the system ``cfg``."""
    sim = Simulator(cfg, num_envs=episodes)
    rng = np.random.default_rng(seed)
    for b in range(episodes):
        sim.reset_one(b, seed, 1000 + b)
    n = sim.optics.n_modes
    images, commands = [sim.observe()[0]], [np.zeros((episodes, n))]
    for _ in range(1, frames):
        c = rng.normal(0.0, command_nm * 1e-9, (episodes, n))
        sim.step_dm(c)
        images.append(sim.observe()[0])
        commands.append(c)
    return np.stack(images, 1), np.stack(commands, 1), sim


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nominal", nargs="*", default=["coronagraph=vvc"], help="overrides of the model's system")
    parser.add_argument("--truth", nargs="*", default=["dm.gain=0.9", "dm.gain_rms=0.05"],
                        help="overrides the simulated system adds to the nominal one")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--command-nm", type=float, default=100.0)
    parser.add_argument("--extra", type=int, default=66, help="nuisance modes of the model beyond the DM's")
    parser.add_argument("--registration", action="store_true", help="also fit the Lyot stop's rotation and shift")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    try:
        nominal = compose("system", [*args.nominal, "sim.engine=torch"])
        truth = compose("system", [*args.nominal, *args.truth, "sim.engine=torch"])
    except (ConfigError, UserError) as exc:
        print(f"calibrate: error: {exc}", file=sys.stderr)
        return 2
    frames, commands, sim = probe_frames(truth, args.episodes, args.frames, args.command_nm, args.seed)
    camera = section(truth, "camera")
    background = float(camera.background_photons)
    offset = 0.0 if camera.subtract_background else background
    optics = OpticalSystem.from_config(nominal)
    t0 = time.time()
    if args.registration:
        reg = fit_registration(optics, frames, commands, background, offset, n_extra=args.extra)
        cal = reg.calibration
    else:
        cal = fit_calibration(OpticalModel(optics, n_extra=args.extra), frames, commands, background, offset)
    wall = time.time() - t0
    g = sim.optics.dm_gains
    err = np.abs(cal.dm_gain - g)
    print(f"calibrate: {args.episodes} episodes x {args.frames} frames, {args.extra} nuisance modes, {wall:.0f} s")
    print(f"  DM gain error |fit - true|: median {np.median(err):.4f}, max {err.max():.4f} "
          f"(nominal model: median {np.median(np.abs(1 - g)):.4f}, max {np.abs(1 - g).max():.4f})")
    print(f"  flux scale {cal.flux_scale:.4f}; reduced chi-square {cal.reduced_chi2:.2f}")
    if args.registration:
        lyot = section(truth, "coronagraph").lyot
        print(f"  Lyot stop: rotation {reg.rotation_deg:.2f} deg (true {lyot.rotation_deg:g}), shift "
              f"({reg.shift[0]:.4f}, {reg.shift[1]:.4f}) D (true ({lyot.shift[0]:g}, {lyot.shift[1]:g}))")
        for r in reg.tried:
            print("    tried rotation %.2f deg, shift (%.4f, %.4f) D: reduced chi-square %.2f" % r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
