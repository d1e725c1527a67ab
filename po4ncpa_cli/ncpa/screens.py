"""Water-vapour NCPA: von Karman OPD screens on the pupil grid (paper Sec. 2.4).

* ``static``: an independent screen per episode, constant within it
  (HCIPy ``FiniteAtmosphericLayer``, oversampling ``ncpa.oversampling`` to keep the low orders of
  L0 = 500 m).
* ``dynamic``: one frozen-flow layer (HCIPy ``InfiniteAtmosphericLayer``) moving at
  ``ncpa.wind_speed_m_s`` towards ``ncpa.wind_direction_deg`` (0: +x, 90: +y), sampled every
  frame (``1 / camera.frame_rate_hz`` seconds).

Every screen is piston-removed (aperture-weighted) and, if ``ncpa.target_rms_nm`` is set, rescaled
to that RMS. A screen is a pure function of its seed: episode ``k`` of base seed ``s`` uses
:func:`episode_seed` ``(s, k)``, so every controller sees the same screens and resumed runs
continue the same sequence.
"""

from __future__ import annotations

import hcipy
import numpy as np

from ..config.sections import NcpaSpec
from ..optics.system import OpticalSystem

# Independent random streams derived from the one user seed.
STREAM_NCPA = 1
STREAM_NOISE = 2
#: The low-wind effect, amplitude maps and AO residual screens (po4ncpa_cli.ncpa.aberrations).
STREAM_LWE = 3
STREAM_AMPLITUDE = 4
STREAM_AO = 5
#: Screens of the per-mode NCPA statistics that scale the agent's commands (estimate_mode_std).
STREAM_ACTION_SCALE = 101
#: Screens of the per-mode NCPA statistics of the phase-diversity controller's prior.
STREAM_PRIOR = 102
#: Sequences of the phase-diversity controller's model of the NCPA's motion (estimate_motion).
STREAM_MOTION = 103


def episode_seed(seed: int, episode: int, stream: int) -> np.random.SeedSequence:
    """Seed of one random stream (NCPA screen or photon noise) of one episode."""
    return np.random.SeedSequence([int(seed), int(stream), int(episode)])


def cn_squared(ncpa: NcpaSpec) -> float:
    """Integrated Cn^2 (m^{1/3}) giving r0 = ``ncpa.r0_m`` at ``ncpa.r0_wavelength_m``."""
    return float(hcipy.Cn_squared_from_fried_parameter(float(ncpa.r0_m), float(ncpa.r0_wavelength_m)))


class NcpaScreen:
    """The NCPA of one sub-environment, as an OPD in metres over the pupil, shape ``(npix,)``.

    ``reset(seed)`` starts an episode; ``advance()`` moves to the next frame. ``opd`` is the
    current frame's screen and ``next_opd`` the next frame's (what an oracle acting now would
    face); for a static screen both are the same.
    """

    def __init__(self, optics: OpticalSystem, ncpa: NcpaSpec, frame_time_s: float):
        self.optics = optics
        self.spec = ncpa
        self.dynamic = ncpa.mode == "dynamic"
        self.frame_time_s = float(frame_time_s)
        self.frame = 0
        self._layer = None
        self._seed = None
        self._scale = 1.0
        self.opd = np.zeros(optics.pupil_grid.size)
        self.next_opd = self.opd

    def _layer_opd(self) -> np.ndarray:
        # HCIPy's phase_for(wavelength) = achromatic / wavelength, with achromatic = 2 pi OPD.
        return self.optics.remove_piston(np.asarray(self._layer.phase_for(1.0)) / (2 * np.pi))

    def reset(self, seed: np.random.SeedSequence) -> None:
        """New independent screen from ``seed`` (a SeedSequence or int), frame 0."""
        rng = np.random.default_rng(seed)
        self.dynamic = self.spec.mode == "dynamic"
        grid = self.optics.pupil_grid
        cn2 = cn_squared(self.spec)
        L0 = float(self.spec.L0_m)
        if self.dynamic:
            angle = np.radians(float(self.spec.wind_direction_deg))
            velocity = float(self.spec.wind_speed_m_s) * np.array([np.cos(angle), np.sin(angle)])
            # HCIPy's layer velocity is that of the pupil over the screen: the screen, seen from
            # the pupil, moves the other way. The NCPA flows towards wind_direction_deg (as on the
            # torch engine), so the layer is given -velocity.
            self._layer = hcipy.InfiniteAtmosphericLayer(grid, cn2, L0, -velocity, seed=rng)
        else:
            self._layer = hcipy.FiniteAtmosphericLayer(grid, cn2, L0, oversampling=int(self.spec.oversampling), seed=rng)
        self.frame = 0
        opd = self._layer_opd()
        self._scale = 1.0
        if self.spec.target_rms_nm is not None:
            # One scale per episode, fixed at frame 0, so the dynamic screen keeps its statistics.
            self._scale = float(self.spec.target_rms_nm) * 1e-9 / float(self.optics.rms(opd))
        self.opd = self._scale * opd
        self.next_opd = self._evolve(1) if self.dynamic else self.opd
        if not self.dynamic:
            self._layer = None  # a static screen is its OPD: nothing more to draw
        self._seed = seed

    def __getstate__(self) -> dict:
        """Picklable (an environment is): HCIPy's frozen-flow layer holds a local function, so a
        dynamic screen is stored as its seed and frame and replayed frame by frame when loaded."""
        state = dict(self.__dict__)
        state["_layer"] = None
        state["_replay"] = self._layer is not None
        return state

    def __setstate__(self, state: dict) -> None:
        replay, frame = state.pop("_replay", False), state["frame"]
        self.__dict__.update(state)
        if replay:
            self.reset(self._seed)
            for _ in range(frame):
                self.advance()

    def set_static(self, opd: np.ndarray) -> None:
        """Replace the NCPA by a fixed OPD (metres, ``(npix,)``) for the rest of the episode."""
        self._layer = None
        self.dynamic = False
        self.frame = 0
        self.opd = self.next_opd = np.asarray(opd, dtype=float)

    def _evolve(self, frame: int) -> np.ndarray:
        self._layer.evolve_until(frame * self.frame_time_s)
        return self._scale * self._layer_opd()

    def advance(self) -> None:
        """Move to the next frame."""
        self.frame += 1
        self.opd = self.next_opd
        if self.dynamic:
            self.next_opd = self._evolve(self.frame + 1)
