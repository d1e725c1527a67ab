"""Training checkpoints: written atomically, read without executing any pickled code.

A checkpoint is one ``torch.save`` file holding only tensors, numbers, strings, lists and dicts,
and is read back with ``torch.load(weights_only=True)``, whose unpickler refuses anything else
(a file carrying pickled code is rejected, never run). Layout (``FORMAT``, ``VERSION``)::

    format        "po4ncpa-checkpoint"
    version       1
    kind          "latest" (everything to resume) | "best" (networks and scales for evaluation)
    config_yaml   the run's resolved config (str)
    packages      JSON of package versions (str)
    agent         Po4ncpaAgent.state_dict(): dynamics and policy weights, both Adam states,
                  per-mode action scale (metres), agent NumPy Generator state, counters,
                  replay buffer (latest only)
    trainer       next episode index, frames, best score, elapsed seconds, the per-episode log
                  rows, and the training episodes not yet written to HDF5 (latest only)
    rng           {"torch": torch CPU RNG state (ByteTensor)}

The simulator needs no RNG state: every episode's screen and noise are seeded by
``(seed, episode)``, so resuming at episode ``k`` replays exactly what an uninterrupted run sees.

Files: ``<run>/checkpoints/latest.pt`` and ``<run>/checkpoints/best.pt``
(:func:`po4ncpa_cli.io.run_dir.checkpoint_path`).
"""

from __future__ import annotations

import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig

from ..config.sections import canonical_section, flatten
from ..errors import ConfigError, UserError, first_line
from .run_dir import RecordedConfigError, checkpoint_path, read_config
from .storage import package_versions
from .files import write_bytes_atomic

FORMAT = "po4ncpa-checkpoint"
VERSION = 1
#: Top-level fields every checkpoint holds, with their types.
REQUIRED_FIELDS = {"kind": str, "config_yaml": str, "agent": dict, "trainer": dict, "rng": dict}
#: Config sections that make the system an agent was trained on (its checkpoint must match them).
SYSTEM_SECTIONS = ("telescope", "coronagraph", "dm", "camera", "ncpa", "aberrations")
#: What a malformed but safely unpickled checkpoint raises when it is taken apart.
MALFORMED = (KeyError, IndexError, TypeError, ValueError, AttributeError, RuntimeError)


class CheckpointError(UserError):
    """A checkpoint that is missing, truncated, corrupt, foreign or unsafe (one-line message)."""


def save_checkpoint(path: Path | str, kind: str, config_yaml: str, agent_state: dict[str, Any],
                    trainer_state: Optional[dict[str, Any]] = None) -> Path:
    """Write a checkpoint atomically (temporary file, fsync, rename): complete or absent."""
    import torch  # here, not at the top: the console script imports this module before any job

    payload = {"format": FORMAT, "version": VERSION, "kind": str(kind), "config_yaml": str(config_yaml),
               "packages": json.dumps(package_versions()), "agent": agent_state, "trainer": trainer_state or {},
               "rng": {"torch": torch.get_rng_state()}}
    buffer = io.BytesIO()  # serialise in memory: torch.save reports a full disk as a RuntimeError
    torch.save(payload, buffer)
    return write_bytes_atomic(path, buffer.getbuffer())


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` onto the CPU; :class:`CheckpointError` on any problem."""
    path = Path(path)
    if path.is_dir():
        candidate = checkpoint_path(path, "latest")
        if not candidate.is_file():
            raise CheckpointError(f"{path}: no checkpoint found (expected {candidate})")
        path = candidate
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    import torch

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path}: refused: the file holds something other than tensors and plain data "
                              f"(possibly code), which is never executed ({first_line(exc)[:160]})") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({first_line(exc)[:160]})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a po4ncpa checkpoint")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')!r}, this po4ncpa reads {VERSION}")
    for key, kind in REQUIRED_FIELDS.items():
        if not isinstance(payload.get(key), kind):
            raise CheckpointError(f"{path}: incomplete po4ncpa checkpoint (no valid '{key}')")
    bad = _non_finite({k: v for k, v in payload["agent"].items() if k != "replay"})
    if bad:
        raise CheckpointError(f"{path}: holds non-finite values (NaN or infinity) in agent/{bad}: a training writes "
                              "none (it stops at the last good checkpoint when it diverges), so this file was changed")
    return payload


def _non_finite(state: Any, where: str = "") -> Optional[str]:
    """The first floating-point tensor of a (nested) state with a NaN or infinity, by its key
    path, or None; without recursion into anything but mappings and sequences."""
    import torch

    stack = [(where, state)]
    while stack:
        key, value = stack.pop()
        if isinstance(value, dict):
            stack += [(f"{key}/{k}".lstrip("/"), v) for k, v in reversed(list(value.items()))]
        elif isinstance(value, (list, tuple)):
            stack += [(f"{key}[{i}]", v) for i, v in reversed(list(enumerate(value)))]
        elif torch.is_tensor(value) and value.is_floating_point() and not bool(torch.isfinite(value).all()):
            return key
    return None


def system_difference(recorded: DictConfig, expected: DictConfig) -> Optional[str]:
    """The first key of :data:`SYSTEM_SECTIONS` on which two configs differ, as
    ``"key=<recorded> (here <expected>)"``; ``None`` if they describe the same system."""
    for name in SYSTEM_SECTIONS:
        a, b = (flatten(canonical_section(c, name), f"{name}.") for c in (recorded, expected))
        for key in a:
            if a[key] != b.get(key):
                return f"{key}={a[key]!r} (here {b.get(key)!r})"
    return None


def load_agent(path: Path | str, spec, device=None, system: Optional[DictConfig] = None):
    """Rebuild a trained PO4NCPA agent (:func:`po4ncpa_cli.agents.make_agent`: CNN or optical
    dynamics) from a checkpoint file (or a run directory: its latest checkpoint) for the system
    described by ``spec``. The agent comes back in evaluation mode (no exploration).

    ``system``: a config (a run's own) whose :data:`SYSTEM_SECTIONS` the checkpoint's recorded
    config must match; a :class:`CheckpointError` names the first key that differs.
    """
    from ..agents import make_agent

    payload = load_checkpoint(path)
    state = payload["agent"]
    try:
        cfg = read_config(payload["config_yaml"], f"{path} (its config)", sections=())
        agent_cfg = read_config(state["agent_config_yaml"], f"{path} (its agent's config)", sections=())
        if agent_cfg.get("name") != "po4ncpa":
            raise ValueError(f"its agent is {str(agent_cfg.get('name'))[:40]!r}, not po4ncpa")
        agent = make_agent(agent_cfg, spec, device=device, seed=int(cfg.seed))
    except RecordedConfigError:
        raise
    except Exception as exc:  # OmegaConf and construction errors of a malformed file
        raise CheckpointError(f"{path}: incomplete or malformed po4ncpa checkpoint ({first_line(exc)[:200]})") from None
    try:
        difference = None if system is None else system_difference(cfg, system)
    except ConfigError as exc:
        raise CheckpointError(f"{path}: malformed config in the checkpoint ({str(exc)[:200]})") from None
    if difference:
        raise CheckpointError(f"{path}: trained on another system than this run's config: {difference}")
    try:
        agent.load_state_dict({k: v for k, v in state.items() if k != "replay"})
    except MALFORMED as exc:
        raise CheckpointError(f"{path}: checkpoint does not fit this configuration ({first_line(exc)[:200]})") from None
    agent.explore = False
    return agent
