"""One propagation interface for both engines, and the factory that picks one from ``sim``.

The simulator (:class:`po4ncpa_cli.sim.simulator.Simulator`) sees one batched engine, whatever
``sim.engine`` names:

* ``torch``: :class:`~po4ncpa_cli.optics.torch_engine.TorchEngine` (tensors on its device, the
  engine's real dtype, OPDs on the aperture support);
* ``hcipy`` (the reference): :class:`HcipyBatchEngine`, an adapter that puts
  :class:`~po4ncpa_cli.optics.system.HcipyEngine` and the :class:`OpticalSystem`'s NumPy algebra
  behind the same methods (float64 arrays; its "support" is the whole pupil grid, so every
  conversion to and from it is the identity).

The interface, batch first (``B`` wavefronts; OPD in metres, coefficients in metres per mode):

``support_opd(opd)`` / ``full_opd(opd_s)``
    pupil grid ``(B, npix)`` to the engine's OPD array ``(B, n_support)`` and back;
``select(x, envs)`` / ``repeat(x, k)`` / ``numpy(x)``
    rows ``envs`` of an engine array, each row ``k`` times, a float64 NumPy copy;
``opd_from_coeffs(c)``, ``residual(ncpa_s, dm_coeffs)``, ``project(opd)``, ``rms(opd)``, ``strehl(opd)``
    the modal algebra and the per-frame figures;
``science_images``, ``psf_images``, ``offaxis_psf_images`` ``(opd, amplitude=None)``
    detector images ``(B, ny, nx)`` photons (NumPy in, NumPy out; an engine array in, an engine
    array out).

:func:`make_engine` builds one from the ``sim`` section's record (:class:`~po4ncpa_cli.config.sections.SimSpec`).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..config.sections import ENGINES, SimSpec
from ..errors import ConfigError
from .system import OpticalSystem


class HcipyBatchEngine:
    """The HCIPy reference behind the batched interface (see the module docstring): exactly the
    NumPy arithmetic of :class:`OpticalSystem` and :class:`~po4ncpa_cli.optics.system.HcipyEngine`,
    one wavefront after the other for the images."""

    name = "hcipy"

    def __init__(self, optics: OpticalSystem):
        self.optics = optics
        self.reference = optics.engine
        self.kind = self.reference.kind
        self.npix = self.n_support = int(optics.pupil_grid.size)

    # ---- arrays --------------------------------------------------------------------------
    def support_opd(self, opd) -> np.ndarray:
        return np.asarray(opd, dtype=float)

    def full_opd(self, opd_s) -> np.ndarray:
        return opd_s

    def select(self, x: np.ndarray, envs) -> np.ndarray:
        return x[np.asarray(envs, dtype=np.int64)]

    def repeat(self, x: np.ndarray, k: int) -> np.ndarray:
        return np.repeat(x, k, axis=0)

    def numpy(self, x) -> np.ndarray:
        return np.array(x, dtype=np.float64)

    # ---- modal algebra and per-frame figures ---------------------------------------------
    def opd_from_coeffs(self, coeffs) -> np.ndarray:
        return self.optics.opd_from_coeffs(coeffs)

    def residual(self, ncpa_s: np.ndarray, dm_coeffs) -> np.ndarray:
        return ncpa_s - self.optics.opd_from_coeffs(dm_coeffs)

    def project(self, opd) -> np.ndarray:
        return self.optics.project(opd)

    def rms(self, opd) -> np.ndarray:
        return self.optics.rms(opd)

    def strehl(self, opd) -> np.ndarray:
        return self.optics.strehl(opd)

    # ---- images --------------------------------------------------------------------------
    def science_images(self, residual_opd, amplitude: Optional[np.ndarray] = None) -> np.ndarray:
        return self.reference.science_images(residual_opd, amplitude)

    def psf_images(self, residual_opd, amplitude: Optional[np.ndarray] = None) -> np.ndarray:
        return self.reference.psf_images(residual_opd, amplitude)

    def offaxis_psf_images(self, residual_opd, amplitude: Optional[np.ndarray] = None) -> np.ndarray:
        return self.reference.offaxis_psf_images(residual_opd, amplitude)


def make_engine(spec: SimSpec, optics: OpticalSystem, device: str = "auto"):
    """The engine ``spec.engine`` names for ``optics``: :class:`HcipyBatchEngine` or a
    :class:`~po4ncpa_cli.optics.torch_engine.TorchEngine` on ``device`` (``auto``, ``cpu``, ``cuda``;
    :func:`po4ncpa_cli.devices.resolve_device`) with ``spec.torch_method`` and ``spec.torch_rank_rtol``."""
    if spec.engine == "hcipy":
        return HcipyBatchEngine(optics)
    if spec.engine == "torch":
        from ..devices import resolve_device
        from .torch_engine import TorchEngine

        return TorchEngine(optics, device=resolve_device(device), method=spec.torch_method,
                           rank_rtol=spec.torch_rank_rtol)
    raise ConfigError(f"sim.engine={spec.engine!r} is not allowed: must be one of {', '.join(ENGINES)}")
