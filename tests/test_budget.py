"""The memory estimate of :mod:`po4ncpa_cli.config.budget` against a real process's peak."""

from __future__ import annotations

import subprocess
import sys

import pytest

from po4ncpa_cli.config import ConfigError, compose
from po4ncpa_cli.config.budget import GIB, MIB, available_bytes, check_memory, memory_terms

#: A frame of 16 environments with 100 AO sub-frames on the default 128-pixel pupil.
AO = ["aberrations.ao.rms_nm=100", "aberrations.ao.subframes=100"]
PEAK = """
import resource, numpy as np
from po4ncpa_cli.config import compose
from po4ncpa_cli.sim.simulator import Simulator
cfg = compose("train", {overrides!r})
sim = Simulator(cfg, num_envs={envs})
for b in range({envs}):
    sim.reset_one(b, 0, b)
sim.step_dm(np.zeros(({envs}, int(cfg.dm.n_modes))))
sim.observe()
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


@pytest.mark.skipif(sys.platform != "linux", reason="ru_maxrss is in KiB on Linux only")
@pytest.mark.slow  # 16 s: a real process measured
def test_estimate_bounds_the_peak_of_a_real_process_within_a_factor_two():
    """Build the default system and observe one frame of 16 environments x 100 AO sub-frames in a
    fresh process: its peak resident memory is below the estimate, and above half of it (an
    estimate so loose would refuse what the machine can run)."""
    envs = 16
    res = subprocess.run([sys.executable, "-c", PEAK.format(overrides=AO, envs=envs)], capture_output=True, text=True,
                         timeout=600, env={"OMP_NUM_THREADS": "1", **dict(__import__("os").environ)})
    assert res.returncode == 0, res.stderr[-2000:]
    peak = int(res.stdout.split()[-1])
    estimate = sum(b for what, b, _ in memory_terms(compose("train", AO), envs, "train.num_envs")
                   if what.startswith(("the optical system", "one frame")))
    assert 0.5 * estimate < peak < estimate, (peak / MIB, estimate / MIB)


def test_refusal_names_the_largest_term_and_its_keys(monkeypatch):
    monkeypatch.setattr("po4ncpa_cli.config.budget.available_bytes", lambda: 4 * GIB)
    cfg = compose("train", ["telescope.pupil_pixels=512"])
    with pytest.raises(ConfigError, match=r"^this command needs about 7\.\d GiB of memory, more than the 4\.0 GiB "
                                          r"available \(largest: the optical system, 7\.\d GiB\): reduce telescope\.pupil_pixels$"):
        check_memory(cfg, 1, "train.num_envs")
    check_memory(compose("train"), 1, "train.num_envs")  # the defaults fit in 4 GiB


def test_replay_and_episode_terms_scale_with_their_keys():
    base = dict((w, b) for w, b, _ in memory_terms(compose("train", ["train.episodes_per_file=1"]), 8, "train.num_envs"))
    more = dict((w, b) for w, b, _ in memory_terms(compose("train", ["agent.replay_capacity=2000",
                                                                     "train.episodes_per_file=3"]), 8, "train.num_envs"))
    assert more["the replay buffer"] == 2 * base["the replay buffer"]
    assert more["the episodes of one episode file"] == 3 * base["the episodes of one episode file"]


def test_available_memory_is_known_on_linux():
    avail = available_bytes()
    if sys.platform == "linux":
        assert avail is not None and 0 < avail < 2 ** 50
