"""What the two Gymnasium wrappers (:mod:`.env`, :mod:`.vector_env`) share: rendering a frame,
the render-mode check and a fresh base seed, and the registered episode length. They live here,
below both, so that ``vector_env`` does not import ``env`` (which imports ``vector_env`` to build
vector environments) and ``env`` does not import the package's ``__init__`` (which builds ``env``'s
environments): no circle. Importing this module imports NumPy and nothing of the simulation."""

from __future__ import annotations

from typing import Optional

import numpy as np

#: Raw contrast range of :func:`render_frame`'s log scale, and its upsampling.
RENDER_LOG10_RANGE = (-5.0, 0.0)
RENDER_UPSAMPLE = 8


def render_frame(frame: np.ndarray, peak: float) -> np.ndarray:
    """``(ny, nx)`` photons -> ``(8 ny, 8 nx, 3)`` uint8: log10 of frame / peak over
    :data:`RENDER_LOG10_RANGE`, inferno colour map, each pixel an 8 x 8 block."""
    from matplotlib import colormaps

    lo, hi = RENDER_LOG10_RANGE
    x = np.log10(np.maximum(np.asarray(frame, dtype=np.float64) / float(peak), 10.0 ** lo))
    rgb = colormaps["inferno"](np.clip((x - lo) / (hi - lo), 0.0, 1.0))[..., :3]
    rgb = np.repeat(np.repeat(rgb, RENDER_UPSAMPLE, axis=0), RENDER_UPSAMPLE, axis=1)
    return (rgb * 255).round().astype(np.uint8)


def check_render_mode(render_mode: Optional[str]) -> None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode={render_mode!r} is not allowed: must be None or 'rgb_array'")


def fresh_seed(rng: np.random.Generator) -> int:
    """A base seed drawn from ``rng`` (non-negative, below 2**63 like every seed of the package)."""
    return int(rng.integers(0, 2 ** 63 - 1))


def _default_episode_steps() -> int:
    """``sim.episode_steps`` of ``conf/system.yaml`` (read as YAML: nothing of the simulation is imported)."""
    from importlib.resources import files

    import yaml

    return int(yaml.safe_load(files("po4ncpa_cli.conf").joinpath("system.yaml").read_text())["sim"]["episode_steps"])


#: Steps per episode of every id of :data:`po4ncpa_cli.ENV_IDS` unless ``max_episode_steps`` says otherwise:
#: ``sim.episode_steps`` of ``conf/system.yaml``, which no preset changes (tests/test_gym_api.py checks it).
#: The registered specs' ``max_episode_steps``: ``gymnasium.make`` wraps its ``TimeLimit`` with it.
ENV_EPISODE_STEPS: int = _default_episode_steps()
