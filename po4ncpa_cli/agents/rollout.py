"""Running controllers over seeded episodes: one loop for training, benchmarks and evaluation.

``run_episodes(sim, agent, seed, episodes)`` runs ``agent`` on the episodes ``episodes`` of base
seed ``seed`` (episode ``k`` has the NCPA screen and photon noise seeded by ``(seed, k)``, so
every controller run with the same arguments faces the same screens and the same noise
realisation up to its own commands). ``B = sim.num_envs`` episodes run side by side.

Frames ``j = 0 .. T`` of each episode (``T = steps``): frame 0 is taken right after the reset
(DM flat), frame ``j >= 1`` after the ``j``-th command. The command chosen after frame ``j`` acts
on frame ``j + 1`` (one-frame delay).
"""

from __future__ import annotations

import time
from typing import Any, Optional, Sequence

import numpy as np

from .base import Agent

#: Per-frame arrays returned by :func:`run_episodes`, with their trailing shapes.
FRAME_KEYS = ("images", "dm_coeffs", "ncpa_coeffs", "residual_rms", "strehl", "reward")


def _simulator(sim_or_env):
    return sim_or_env.sim if hasattr(sim_or_env, "sim") and not hasattr(sim_or_env, "reset_one") else sim_or_env


def run_episodes(sim_or_env, agent: Agent, seed: int, episodes: Sequence[int], steps: Optional[int] = None,
                 keep_images: bool = True) -> dict[str, Any]:
    """Run ``agent`` on ``episodes`` (episode indices) of base seed ``seed``.

    ``sim_or_env``: a :class:`~po4ncpa_cli.sim.Simulator` or an environment holding one as
    ``.sim``. ``steps``: commands per episode (default ``cfg.sim.episode_steps``).

    Returns a dict of arrays, leading axes ``(n_episodes, T + 1)``: ``images`` ``(..., ny, nx)``
    float32 photons as observed (absent if not ``keep_images``), ``dm_coeffs`` and
    ``ncpa_coeffs`` ``(..., n_modes)`` metres (the command on the DM during the frame; the
    projection of the frame's NCPA), ``residual_rms`` metres (whole residual, piston removed),
    ``strehl`` (exact), ``reward``; ``episode`` ``(n_episodes,)``; and ``timing`` (seconds spent
    in the simulator and in the agent's ``act``).
    """
    sim = _simulator(sim_or_env)
    steps = int(sim.cfg.sim.episode_steps if steps is None else steps)
    episodes = [int(k) for k in episodes]
    n_b = sim.num_envs
    out: dict[str, list] = {k: [] for k in FRAME_KEYS}
    t_sim = t_agent = 0.0
    for start in range(0, len(episodes), n_b):
        chunk = episodes[start:start + n_b]
        # Spare sub-environments of a last, short chunk repeat its last episode; discarded below.
        padded = chunk + [chunk[-1]] * (n_b - len(chunk))
        frames: dict[str, list] = {k: [] for k in FRAME_KEYS}
        t0 = time.perf_counter()
        for b, k in enumerate(padded):
            sim.reset_one(b, int(seed), k)
        obs, reward, info = sim.observe()
        t1 = time.perf_counter()
        agent.begin_episode(obs, info)
        t_sim += t1 - t0
        for j in range(steps + 1):
            frames["images"].append(obs)
            frames["reward"].append(reward)
            for key in ("dm_coeffs", "ncpa_coeffs", "residual_rms", "strehl"):
                frames[key].append(np.asarray(info[key]))
            if j == steps:
                break
            t0 = time.perf_counter()
            action = agent.act(obs, info)
            t1 = time.perf_counter()
            sim.step_dm(action)
            obs, reward, info = sim.observe()
            t_agent += t1 - t0
            t_sim += time.perf_counter() - t1
        for key in FRAME_KEYS:
            if key == "images" and not keep_images:
                continue
            out[key].append(np.stack(frames[key], axis=1)[: len(chunk)])
    result: dict[str, Any] = {k: np.concatenate(v) for k, v in out.items() if v}
    result["episode"] = np.asarray(episodes, dtype=np.int64)
    result["timing"] = {"simulation_s": t_sim, "agent_s": t_agent}
    return result


def summarize(result: dict[str, Any], skip: int = 3) -> dict[str, float]:
    """Mean figures over frames ``skip + 1 .. T`` of every episode (the paper drops the first
    three of 20 steps): ``residual_rms_nm`` (mean), ``residual_rms_nm_median``, ``strehl`` (mean),
    ``frames`` counted."""
    rms = np.asarray(result["residual_rms"])[:, skip + 1:] * 1e9
    strehl = np.asarray(result["strehl"])[:, skip + 1:]
    return {"residual_rms_nm": float(rms.mean()), "residual_rms_nm_median": float(np.median(rms)),
            "strehl": float(strehl.mean()), "frames": int(rms.size)}


def to_storage(result: dict[str, Any], controller: str, seed: int) -> list[dict[str, Any]]:
    """Episodes of a :func:`run_episodes` result in the layout of :func:`po4ncpa_cli.storage.write_episodes`."""
    eps = []
    for i, k in enumerate(result["episode"]):
        ep = {"episode": int(k), "controller": str(controller), "seed": int(seed)}
        for key in FRAME_KEYS:
            if key in result:
                ep[key] = result[key][i]
        eps.append(ep)
    return eps
