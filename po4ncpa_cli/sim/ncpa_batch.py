"""The NCPA of ``B`` sub-environments behind one interface, whatever the engine.

:func:`make_ncpa` gives the simulator the batched NCPA of its engine
(:mod:`po4ncpa_cli.optics.engines`): :class:`ScreenBatch` (one HCIPy
:class:`~po4ncpa_cli.ncpa.screens.NcpaScreen` per sub-environment, NumPy) for ``hcipy``,
:class:`~po4ncpa_cli.ncpa.torch_screens.TorchNcpa` (tensors on the aperture support) for
``torch``. Both have ``reset(b, seed)``, ``set_static(b, opd)``, ``advance()``; ``opd`` and
``next_opd`` ``(B, n_support)`` engine arrays (metres); ``frame`` and ``dynamic`` ``(B,)`` NumPy
arrays; ``version`` (incremented whenever ``opd`` may have changed); ``plan_frames`` (frames a
frozen-flow screen is drawn for at reset, or None: no limit).
"""

from __future__ import annotations

import numpy as np

from ..config.sections import NcpaSpec
from ..ncpa.screens import NcpaScreen


class ScreenBatch:
    """``B`` HCIPy screens as one batch (see the module docstring); ``screens[b]`` is sub-environment
    ``b``'s :class:`~po4ncpa_cli.ncpa.screens.NcpaScreen`."""

    #: HCIPy's frozen-flow layer extrudes its screen as it goes: no planned length.
    plan_frames = None

    def __init__(self, engine, ncpa: NcpaSpec, frame_time_s: float, num_envs: int):
        self.screens = [NcpaScreen(engine.optics, ncpa, frame_time_s) for _ in range(int(num_envs))]
        self.version = 0

    @property
    def opd(self) -> np.ndarray:
        return np.stack([s.opd for s in self.screens])

    @property
    def next_opd(self) -> np.ndarray:
        return np.stack([s.next_opd for s in self.screens])

    @property
    def frame(self) -> np.ndarray:
        return np.array([s.frame for s in self.screens])

    @property
    def dynamic(self) -> np.ndarray:
        return np.array([s.dynamic for s in self.screens], dtype=bool)

    def reset(self, b: int, seed) -> None:
        self.screens[b].reset(seed)
        self.version += 1

    def set_static(self, b: int, opd: np.ndarray) -> None:
        self.screens[b].set_static(opd)
        self.version += 1

    def advance(self) -> None:
        for screen in self.screens:
            screen.advance()
        if self.dynamic.any():
            self.version += 1


class ScreenView:
    """``sim.screens[b]`` of a batched NCPA: read-only ``opd`` / ``next_opd`` ``(npix,)`` (NumPy,
    metres, zero outside the aperture on the torch engine), ``frame``, ``dynamic``."""

    def __init__(self, ncpa, b: int):
        self._ncpa, self._b = ncpa, b

    def _row(self, opd) -> np.ndarray:
        engine = self._ncpa.engine
        return engine.numpy(engine.full_opd(opd[self._b:self._b + 1]))[0]

    @property
    def opd(self) -> np.ndarray:
        return self._row(self._ncpa.opd)

    @property
    def next_opd(self) -> np.ndarray:
        return self._row(self._ncpa.next_opd)

    @property
    def frame(self) -> int:
        return int(self._ncpa.frame[self._b])

    @property
    def dynamic(self) -> bool:
        return bool(self._ncpa.dynamic[self._b])


def make_ncpa(engine, ncpa: NcpaSpec, frame_time_s: float, num_envs: int, plan_frames: int):
    """``(the batched NCPA, one screen per sub-environment)`` for ``engine``: for ``hcipy`` the
    :class:`ScreenBatch` and its own screens, for ``torch`` a
    :class:`~po4ncpa_cli.ncpa.torch_screens.TorchNcpa` drawing frozen-flow screens for
    ``plan_frames`` frames, and a :class:`ScreenView` of each row."""
    if engine.name == "hcipy":
        batch = ScreenBatch(engine, ncpa, frame_time_s, num_envs)
        return batch, batch.screens
    from ..ncpa.torch_screens import TorchNcpa

    batch = TorchNcpa(engine, ncpa, frame_time_s, num_envs, plan_frames)
    return batch, [ScreenView(batch, b) for b in range(num_envs)]
