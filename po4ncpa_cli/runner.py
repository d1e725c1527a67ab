"""The one episode loop: controllers acting on seeded episodes of a simulator.

Training, validation, ``po4ncpa evaluate`` and ``make bench-learning`` all run their episodes
through :func:`run_controllers` (``run_episodes`` is its one-controller form), so every figure of
the package is taken on the same frames the same way.

Seeds: episode ``k`` of base seed ``seed`` has the NCPA screen and photon noise seeded by
``(seed, k)`` (:func:`po4ncpa_cli.ncpa.screens.episode_seed`), so every controller run with the
same arguments faces the same screens and the same noise realisation up to its own commands.

Frames ``t = 0 .. T`` of an episode of ``T`` commands: frame 0 is taken right after the reset (DM
flat), frame ``t >= 1`` after the ``t``-th command. The command chosen after frame ``t`` acts on
frame ``t + 1`` (one-frame delay). Every metric leaves out frames ``t < FIRST_KEPT_FRAME`` (the
paper drops the first three steps of every episode).
"""

from __future__ import annotations

import time
from typing import Any, Mapping, Optional, Protocol, Sequence

import numpy as np

from .agents.base import Agent
from .metrics import FIRST_KEPT_FRAME  # noqa: F401 (where the episode loop's users read it)

#: Per-frame arrays of a run, with their trailing shapes (see :func:`run_controllers`).
FRAME_KEYS = ("images", "dm_coeffs", "ncpa_coeffs", "residual_rms", "strehl", "reward", "time")
#: The per-frame arrays a training episode file holds (po4ncpa_cli.io.storage layout).
TRAINING_KEYS = ("images", "dm_coeffs", "ncpa_coeffs", "residual_rms", "strehl", "reward")


class FrameHook(Protocol):
    """Called by :func:`run_controllers` around each batch of episodes (e.g. to record noise-free images)."""

    def start_batch(self, index: int, n_batches: int, episodes: Sequence[int]) -> None: ...

    def frame(self, t: int, sim) -> None: ...

    def end_batch(self) -> None: ...


def _slice_info(info: dict, sl: slice) -> dict:
    return {k: v[sl] for k, v in info.items()}


def _act(controllers: Mapping[str, Agent], blocks: Sequence[slice], obs, info, shape, t_agent: dict) -> np.ndarray:
    """Every controller's commands for its block of sub-environments, ``(B, n_modes)``; the time
    each spends in ``act`` is added to ``t_agent``."""
    actions = []
    for name, sl in zip(controllers, blocks):
        ta = time.perf_counter()
        actions.append(np.asarray(controllers[name].act(obs[sl], _slice_info(info, sl)), dtype=float).reshape(shape))
        t_agent[name] += time.perf_counter() - ta
    return np.concatenate(actions)


def _record(frames: dict[str, list], obs, reward, info: dict) -> None:
    """Append one frame's arrays to ``frames`` (those of its keys; see :func:`run_controllers`)."""
    frames["reward"].append(reward)
    if "images" in frames:
        frames["images"].append(obs)
    for key in ("dm_coeffs", "ncpa_coeffs", "residual_rms", "strehl", "time"):
        frames[key].append(np.asarray(info[key]))
    if "commands" in frames:
        # With a DM gain error dm_coeffs is the DM's shape (the truth the metrics need) and
        # commands what the controllers sent (they see it as info["dm_coeffs"]).
        frames["commands"].append(frames["dm_coeffs"].pop())
        frames["dm_coeffs"].append(np.asarray(info["dm_shape_coeffs"]))


def run_controllers(sim, controllers: Mapping[str, Agent], seed: int, episodes: Sequence[int], commands: int,
                    keep_images: bool = True, hook: Optional[FrameHook] = None) -> dict[str, dict[str, Any]]:
    """Run every controller on the episodes ``episodes`` (indices) of base seed ``seed``.

    The ``B = sim.num_envs`` sub-environments are shared out in blocks: controller ``c`` (in the
    mapping's order) runs ``nb = B // len(controllers)`` episodes at once on sub-environments
    ``c * nb .. (c + 1) * nb - 1``. A short last batch is padded by repeating its first episode
    (simulated, then dropped). ``commands``: commands per episode, so ``commands + 1`` frames.

    Returns ``{name: result}``; each result holds arrays with leading axes ``(n_episodes,
    commands + 1)``: ``images`` ``(..., ny, nx)`` float32 photons as observed (absent unless
    ``keep_images``), ``dm_coeffs`` and ``ncpa_coeffs`` ``(..., n_modes)`` metres (the command on
    the DM during the frame; the projection of the frame's NCPA), ``residual_rms`` metres (whole
    residual, piston removed), ``strehl`` (exact), ``reward``, ``time`` (s); ``episode``
    ``(n_episodes,)``; and ``timing`` (seconds in the simulator, and in this controller's ``act``).
    With a DM gain error (``sim.dm_gains``) ``dm_coeffs`` is the shape the DM took (gain x command)
    and ``commands`` ``(..., n_modes)`` the commands themselves.
    """
    names = list(controllers)
    nc = len(names)
    if sim.num_envs % nc:
        raise ValueError(f"simulator has {sim.num_envs} sub-environments; not a multiple of {nc} controllers")
    nb = sim.num_envs // nc
    n = sim.optics.n_modes
    blocks = [slice(c * nb, (c + 1) * nb) for c in range(nc)]
    keys = [k for k in FRAME_KEYS if keep_images or k != "images"]
    if getattr(sim, "dm_gains", None) is not None:  # a DM gain error: the commands beside the DM's shape
        keys.append("commands")
    episodes = [int(k) for k in episodes]
    batches = [episodes[i:i + nb] for i in range(0, len(episodes), nb)]
    out: dict[str, dict[str, list]] = {name: {k: [] for k in keys} for name in names}
    t_sim, t_agent = 0.0, dict.fromkeys(names, 0.0)
    for bi, batch in enumerate(batches):
        padded = batch + [batch[0]] * (nb - len(batch))
        if hook is not None:
            hook.start_batch(bi, len(batches), batch)
        frames: dict[str, list] = {k: [] for k in keys}
        t0 = time.perf_counter()
        for c in range(nc):
            for j, k in enumerate(padded):
                sim.reset_one(c * nb + j, int(seed), k)
        obs = info = None
        for t in range(commands + 1):
            if t > 0:
                actions = _act(controllers, blocks, obs, info, (nb, n), t_agent)
                t0 = time.perf_counter()
                sim.step_dm(actions)
            obs, reward, info = sim.observe()
            t_sim += time.perf_counter() - t0
            if t == 0:
                for name, sl in zip(names, blocks):
                    controllers[name].begin_episode(obs[sl], _slice_info(info, sl))
            _record(frames, obs, reward, info)
            if hook is not None:
                hook.frame(t, sim)
        if hook is not None:
            hook.end_batch()
        for key in keys:
            stacked = np.stack(frames[key], axis=1)
            for name, sl in zip(names, blocks):
                out[name][key].append(stacked[sl][: len(batch)])
    results = {}
    for name in names:
        result: dict[str, Any] = {k: np.concatenate(v) for k, v in out[name].items()}
        result["episode"] = np.asarray(episodes, dtype=np.int64)
        result["timing"] = {"simulation_s": t_sim, "agent_s": t_agent[name]}
        results[name] = result
    return results


def run_episodes(sim_or_env, agent: Agent, seed: int, episodes: Sequence[int], steps: Optional[int] = None,
                 keep_images: bool = True) -> dict[str, Any]:
    """One controller on all sub-environments: :func:`run_controllers`'s result for ``agent``.

    ``sim_or_env``: a :class:`~po4ncpa_cli.sim.simulator.Simulator` or an environment holding
    one as ``.sim``. ``steps``: commands per episode (default the simulator's ``episode_steps``).
    """
    sim = sim_or_env.sim if hasattr(sim_or_env, "sim") and not hasattr(sim_or_env, "reset_one") else sim_or_env
    steps = int(sim.episode_steps if steps is None else steps)
    return run_controllers(sim, {"agent": agent}, seed, episodes, steps, keep_images=keep_images)["agent"]


def summarize(result: dict[str, Any], discard: int = FIRST_KEPT_FRAME) -> dict[str, float]:
    """Mean figures over the kept frames ``t >= discard`` of every episode: ``residual_rms_nm``
    (mean), ``residual_rms_nm_median``, ``strehl`` (mean of the instantaneous Strehl), ``frames``
    counted."""
    rms = np.asarray(result["residual_rms"])[:, discard:] * 1e9
    strehl = np.asarray(result["strehl"])[:, discard:]
    return {"residual_rms_nm": float(rms.mean()), "residual_rms_nm_median": float(np.median(rms)),
            "strehl": float(strehl.mean()), "frames": int(rms.size)}


def to_storage(result: dict[str, Any], controller: str, seed: int, keys: Sequence[str] = TRAINING_KEYS) -> list[dict[str, Any]]:
    """Episodes of a run's result in the layout of :func:`po4ncpa_cli.io.storage.write_episodes`."""
    eps = []
    for i, k in enumerate(result["episode"]):
        ep = {"episode": int(k), "controller": str(controller), "seed": int(seed)}
        for key in keys:
            if key in result:
                ep[key] = result[key][i]
        if "commands" in result:  # a DM gain error: the files' actions are the commands, not the shape
            ep["actions"] = result["commands"][i][1:]
        eps.append(ep)
    return eps
