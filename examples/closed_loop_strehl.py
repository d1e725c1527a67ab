"""The phase-diversity controller in closed loop on 20 static VVC episodes (seed 1000, episodes
0-19: the screens of docs/phase-diversity.md's ablations, never an evaluation's), one thread:
the mean instantaneous Strehl of the frames kept, the worst episode's, the guard's and the
lost-fit restarts' counts and the controller's time per frame per episode.

    python examples/closed_loop_strehl.py <r0_m> <frames> <left out> [agent key=value ...]
    python examples/closed_loop_strehl.py 30 40 20 estimator=outputs/estimators/vvc.pt lead_rad=0.15

(``po4ncpa evaluate run=none ...`` gives the Strehl of the time-averaged PSF on the same screens;
this script is the quicker sweep of one controller's settings.)
"""

import sys
import time

import torch
import yaml

from po4ncpa_cli.agents import AgentSpec, make_agent
from po4ncpa_cli.config import compose
from po4ncpa_cli.config.compose import agent_config
from po4ncpa_cli.runner import run_controllers
from po4ncpa_cli.sim.simulator import Simulator

torch.set_num_threads(1)
r0, steps, discard = float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
settings = [a.split("=", 1) for a in sys.argv[4:]]
cfg = compose("train", ["coronagraph=vvc", "sim.engine=torch", "device=cpu", f"ncpa.r0_m={r0}"])
sim = Simulator(cfg, num_envs=20)
acfg = agent_config("phase_diversity")
for key, value in settings:
    acfg[key] = yaml.safe_load(value)
agent = make_agent(acfg, AgentSpec.from_simulator(sim), seed=0)
t0 = time.time()
res = run_controllers(sim, {"pd": agent}, 1000, list(range(20)), steps, keep_images=False)["pd"]
kept = res["strehl"][:, discard:]
print(f"r0={r0:g} m {dict(settings)}: mean instantaneous Strehl {100 * kept.mean():.2f} %, worst episode "
      f"{100 * kept.mean(1).min():.2f} %, guards {agent.estimator.guards}, restarts {agent.estimator.restarts}, "
      f"{time.time() - t0:.0f} s, "
      f"controller {1e3 * res['timing']['agent_s'] / (20 * steps):.1f} ms per frame per episode")
