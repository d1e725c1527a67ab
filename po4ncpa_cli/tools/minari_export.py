"""Export po4ncpa episode files (training or evaluation) to a Minari dataset, for offline RL.

    pip install -e ".[minari]"
    python -m po4ncpa_cli.tools.minari_export outputs/train/svc_static/<time>/eval/<time>/episodes_open_loop.h5 \
        --dataset-id po4ncpa/svc-static/open-loop-v0

The dataset goes where Minari keeps its datasets (``MINARI_DATASETS_PATH``, default
``~/.minari/datasets``); ``minari.load_dataset(<id>)`` reads it back, and its
``recover_environment()`` rebuilds the system the episodes ran on (the dataset's ``env_spec``:
:func:`po4ncpa_cli.sim.env.recorded_spec`, the files' config with physical spaces and episodes of
the files' length; needs po4ncpa installed). Each episode of ``T`` frames becomes a Minari episode
of ``T - 1`` steps, in the units and dtypes of that environment's spaces (``env.spaces=physical``):

* ``observations`` ``(T, ny, nx)`` float32 photons per pixel: the frames ``images``;
* ``actions`` ``(T - 1, n_modes)`` float32 metres (the action space's dtype; the files hold float64):
  the file's ``actions`` (``actions[t]`` is computed from frame ``t`` and on the DM during frame ``t + 1``);
* ``rewards`` ``(T - 1,)``: ``reward[1:]`` (frame ``t + 1``'s reward is what ``actions[t]`` earned);
* ``terminations`` all false, ``truncations`` true at the last step (episodes end by time only);
* ``infos`` ``(T, ...)``: ``strehl``, ``residual_rms`` (metres), ``ncpa_coeffs`` and ``dm_coeffs``
  (metres; ``ncpa_coeffs`` is privileged: the true NCPA, not an observation).

Each Minari episode's ``seed`` is the base seed of the file (an episode ``k`` is replayed by
``NcpaEnv.reset(seed=s, options={"episode": k})``, not by ``reset(seed=s)`` alone); its Minari id is
its position in the export. All files must hold the same system (one config) and episodes of one
length; the dataset's description holds that config (``config_yaml``) too.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Optional, Sequence

import gymnasium as gym
import numpy as np
from ..config import validate
from ..errors import ConfigError, UserError, first_line
from ..io.run_dir import read_config
from ..io.storage import read_episodes
from ..sim.env import recorded_spec

INFO_KEYS = ("strehl", "residual_rms", "ncpa_coeffs", "dm_coeffs")


def episode_buffers(paths: Sequence[Path | str]):
    """``(buffers, env_spec, config_yaml)`` of the episode files ``paths``: Minari episode buffers
    (the files' dtypes; :func:`export` casts them to the spaces') and the ``gymnasium.EnvSpec`` of
    the files' system (:func:`po4ncpa_cli.sim.env.recorded_spec`)."""
    from minari.data_collector import EpisodeBuffer

    buffers, config, shape, n_modes, steps_per_episode = [], None, None, None, None
    for path in paths:
        episodes, attrs = read_episodes(path)
        if "config_yaml" not in attrs:
            raise ValueError(f"{path}: no config_yaml attribute (the config of the system its episodes ran on), "
                             "which the dataset must carry: export files written by po4ncpa")
        if config is None:
            config = str(attrs["config_yaml"])
        elif str(attrs["config_yaml"]) != config:
            raise ValueError(f"{path}: another system's episodes (its config_yaml differs from the first file's): "
                             "export one system per dataset")
        for ep in episodes:
            images = np.asarray(ep["images"], dtype=np.float32)
            # Files written before the layout had `actions` hold the same commands as dm_coeffs[1:].
            actions = np.asarray(ep.get("actions", np.asarray(ep["dm_coeffs"])[1:]), dtype=np.float64)
            if shape is not None and (images.shape[1:] != shape or actions.shape[1] != n_modes):
                raise ValueError(f"{path}: episode {ep['episode']} has images {images.shape[1:]} and {actions.shape[1]} "
                                 f"modes, the first had {shape} and {n_modes}")
            shape, n_modes = images.shape[1:], actions.shape[1]
            steps = len(actions)
            if steps_per_episode is not None and steps != steps_per_episode:
                raise ValueError(f"{path}: episode {ep['episode']} has {steps} steps, the first had {steps_per_episode}: "
                                 "export episodes of one length per dataset (its environment's max_episode_steps)")
            steps_per_episode = steps
            buffers.append(EpisodeBuffer(
                id=len(buffers), seed=int(ep["seed"]), observations=images, actions=actions,
                rewards=np.asarray(ep["reward"], dtype=np.float64)[1:],
                terminations=np.zeros(steps, dtype=bool), truncations=np.arange(steps) == steps - 1,
                infos={k: np.asarray(ep[k]) for k in INFO_KEYS if k in ep}))
    if not buffers:
        raise ValueError("no episodes in the given files")
    recorded = read_config(config, f"{paths[0]} (its config_yaml)")  # RecordedConfigError: unreadable, not po4ncpa's
    try:
        validate(recorded)
    except ConfigError as exc:
        raise ValueError(f"{paths[0]}: its config_yaml is not a po4ncpa config ({first_line(exc)})") from None
    return buffers, recorded_spec(config, steps_per_episode), config


def _in_space_dtypes(buffers, observation_space: gym.spaces.Box, action_space: gym.spaces.Box):
    """``buffers`` with observations and actions cast to the spaces' dtypes; refused if their shapes differ."""
    first = buffers[0]
    if first.observations.shape[1:] != observation_space.shape or first.actions.shape[1:] != action_space.shape:
        raise ValueError(f"the episodes' frames {first.observations.shape[1:]} and commands {first.actions.shape[1:]} "
                         f"are not the shapes of their environment's spaces {observation_space.shape} and "
                         f"{action_space.shape}")
    return [dataclasses.replace(b, observations=b.observations.astype(observation_space.dtype),
                                actions=b.actions.astype(action_space.dtype)) for b in buffers]


def export(paths: Sequence[Path | str], dataset_id: str, author: Optional[str] = None):
    """Write the Minari dataset ``dataset_id`` from the episode files ``paths``; returns it."""
    try:
        import minari
    except ImportError:
        raise UserError("minari is not installed: pip install -e \".[minari]\"") from None

    buffers, spec, config = episode_buffers(paths)
    env = gym.make(spec)  # the system the episodes ran on: its spaces are the dataset's
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    return minari.create_dataset_from_buffers(
        dataset_id, _in_space_dtypes(buffers, obs_space, act_space), env=spec, observation_space=obs_space,
        action_space=act_space, author=author, algorithm_name="po4ncpa",
        description="NCPA correction behind a vortex coronagraph (po4ncpa). Config of the episodes:\n" + config)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="po4ncpa episode files (.h5)")
    parser.add_argument("--dataset-id", required=True, help="Minari id, e.g. po4ncpa/svc-static/open-loop-v0")
    parser.add_argument("--author", default=None)
    args = parser.parse_args(argv)
    try:
        dataset = export(args.files, args.dataset_id, args.author)
    except (UserError, ValueError, OSError) as exc:  # unreadable files, an existing dataset id
        print(f"minari_export: error: {exc}", file=sys.stderr)
        return 2
    print(f"minari_export: {dataset.total_episodes} episodes, {dataset.total_steps} steps -> {args.dataset_id}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
