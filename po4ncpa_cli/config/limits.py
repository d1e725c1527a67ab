"""The limits every range table shares, and the two type tests they use (no import of its own)."""

from __future__ import annotations

from typing import Any

#: Most episodes simulated side by side (train.num_envs, evaluate.batch_episodes): 1e6 asked for
#: 7 and 28 GB before allocating anything useful.
MAX_BATCH = 4096
#: Episodes of one command (a training, an evaluation protocol, inspect's screens), and every
#: period counted in episodes: 1e7 episodes of a second each are 4 months of one core.
MAX_EPISODES = 10_000_000


def is_int(v: Any) -> bool:
    """An integer, not a bool (``true`` is no episode count)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """An int or a float, not a bool."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def int_in(lo: int, hi: int) -> tuple:
    """``(test, allowed)`` of a range row for an integer in ``[lo, hi]`` (every count has a bound)."""
    return (lambda v, c: is_int(v) and lo <= v <= hi), f"an integer in [{lo}, {hi}]"


def number_in(lo: float, hi: float, open_low: bool = False) -> tuple:
    """``(test, allowed)`` of a range row for a number in ``[lo, hi]`` (``(lo, hi]`` with ``open_low``)."""
    def ok(v, c) -> bool:
        return is_number(v) and (lo < v if open_low else lo <= v) and v <= hi
    return ok, f"a number in {'(' if open_low else '['}{lo:g}, {hi:g}]"
#: Jobs of one multirun (``-m``): each is composed and checked before the first starts (about half
#: a second each), and each is a run directory; ``seed=range(0,100000)`` would check for 14 hours.
MAX_JOBS = 1000
#: Seeds are stored as int64 (HDF5 attributes, checkpoints).
MAX_SEED = 2 ** 63
#: Frames per episode: 1e5 frames of a 33 x 33 image are 0.4 GB per episode on disk.
MAX_STEPS = 100_000
