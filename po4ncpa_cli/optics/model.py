"""A differentiable optical model: focal-plane fields and images of a modal pupil residual.

Built from an :class:`~po4ncpa_cli.optics.system.OpticalSystem` (the physics records of a
system), not from a running simulator: the same operators as the batched engine
(:meth:`po4ncpa_cli.optics.torch_engine.TorchEngine.detector_fields`, shared per process), so its
images are the simulator's noise-free images of the same residual.

Quantities (batch first, torch tensors on the model's device):

* ``c`` ``(N, n_total)``: the residual in radians of phase per orthonormal mode (metres of RMS
  OPD times :attr:`OpticalModel.phase_per_m`). Modes ``0 .. n_commanded - 1`` are the DM's
  (Noll ``dm.first_noll ..``), the ``n_extra`` after them are the next Noll indices
  ("nuisance" modes: part of the aberration the DM does not command but a fit may estimate).
* fields ``(N, n_c, n_det)`` complex, one per vortex charge (``n_c`` = 1 for the SVC and without
  coronagraph, 2 for the VVC), scaled so that ``|field|^2`` is in units of the off-axis PSF peak;
* images ``(N, n_det)``: the mean over charges of ``|field|^2``, i.e. raw contrast (the science
  image divided by :attr:`OpticalModel.peak_photons`), ``n_det = ny * nx`` in the detector's order.

Two field models: ``"exact"`` propagates ``exp(i c . M)`` (what the simulator computes, up to the
mode truncation of the residual), ``"linear"`` its first order ``f0 + sum_k c_k G_k`` (cheaper:
no pupil-plane arithmetic). :meth:`OpticalModel.jacobian` is the exact derivative of the images
(``n_total`` propagations per residual: for tests and small systems);
:meth:`OpticalModel.jacobian_frozen` the Gauss-Newton approximation that holds the field
response at its value for a zero residual, ``dI/dc_k ~ 2 mean_l Re(conj(f_l) G_{k,l})``, exact to
first order in the residual and as cheap as one image.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from .system import OpticalSystem, orthonormal_zernike_modes
from .torch_engine import TorchEngine

FIELD_MODELS = ("exact", "linear")


class OpticalModel:
    """Images of modal residuals through the optics of ``optics``; see the module docstring.

    Parameters
    ----------
    optics : OpticalSystem
        The system modelled (it may differ from the simulated one on purpose).
    n_extra : int
        Nuisance modes after the DM's: Noll ``first_noll + n_modes .. + n_extra - 1``,
        orthonormalised over the same aperture with the DM's modes (which stay unchanged).
    field : {"exact", "linear"}
        Field model of :meth:`fields`.
    device, dtype
        Where and in which complex dtype the arithmetic runs (complex64 default).
    """

    def __init__(self, optics: OpticalSystem, n_extra: int = 0, field: str = "exact", device="cpu",
                 dtype=torch.complex64):
        if field not in FIELD_MODELS:
            raise ValueError(f"field={field!r} is not allowed: must be one of {', '.join(FIELD_MODELS)}")
        self.optics = optics
        self.field = field
        self.engine = TorchEngine(optics, device=device, dtype=dtype)
        eng = self.engine
        self.device, self.dtype, self.rdtype = eng.device, eng.dtype, eng.rdtype
        self.n_commanded = optics.n_modes
        self.n_extra = int(n_extra)
        self.n_total = self.n_commanded + self.n_extra
        first = int(optics.dm.first_noll)
        #: Noll index of each modelled mode ``(n_total,)``.
        self.noll_indices = np.arange(first, first + self.n_total)
        if self.n_extra:
            modes = orthonormal_zernike_modes(optics.pupil_grid, np.asarray(optics.aperture, float), optics.diameter_m,
                                              first, self.n_total)
        else:
            modes = np.asarray(optics.modes)
        #: The modes on the pupil grid ``(n_total, npix)``, dimensionless, orthonormal under the
        #: aperture weights (the first ``n_commanded`` are the DM's).
        self.modes = modes
        self.modes_t = torch.as_tensor(modes[:, eng.support], dtype=self.rdtype, device=self.device)  # (n_total, n_sup)
        self.phase_per_m = eng.phase_per_m
        #: Off-axis PSF peak (photons per pixel per frame): the unit of the images.
        self.peak_photons = float(optics.offaxis_peak_photons)
        self.image_shape = optics.image_shape
        self.n_det = self.image_shape[0] * self.image_shape[1]
        self.n_charges = max(len(optics.vortex_charges), 1)
        scale = 1.0 / np.sqrt(self.peak_photons)
        ones = torch.ones((1, eng.n_support), dtype=self.dtype, device=self.device)
        with torch.no_grad():
            #: Fields of the unaberrated pupil ``(n_c, n_det)`` and the field response
            #: ``G = df/dc`` at zero residual ``(n_total, n_c, n_det)``.
            self.f0 = (eng.detector_fields(ones) * scale)[0]
            self.G = torch.cat([eng.detector_fields(1j * self.modes_t[k:k + 64].to(self.dtype)) * scale
                                for k in range(0, self.n_total, 64)])
        self._G_real = torch.cat([self.G.real, self.G.imag], dim=1).contiguous()    # (n_total, 2 n_c, n_det)
        self._scale = scale

    # ---- fields and images -------------------------------------------------------------------
    def fields(self, c: torch.Tensor) -> torch.Tensor:
        """Detector fields ``(N, n_c, n_det)`` of residuals ``c`` ``(N, n_total)`` radians."""
        c = torch.as_tensor(c, device=self.device)
        if self.field == "linear":
            return self.f0[None] + torch.einsum("nk,kcp->ncp", c.to(self.dtype), self.G)
        phase = c.to(self.rdtype) @ self.modes_t
        return self.engine.detector_fields(torch.complex(torch.cos(phase), torch.sin(phase))) * self._scale

    def images(self, c: torch.Tensor, fields: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Raw-contrast images ``(N, n_det)`` of residuals ``c`` ``(N, n_total)`` radians (or of
        their ``fields`` when given)."""
        f = self.fields(c) if fields is None else fields  # c may be None when fields are given
        return (f.real ** 2 + f.imag ** 2).mean(dim=1)

    def jacobian_frozen(self, fields: torch.Tensor) -> torch.Tensor:
        """Gauss-Newton Jacobian ``(N, n_total, n_det)`` (raw contrast per radian) at residuals whose
        fields are ``fields`` ``(N, n_c, n_det)``: ``2 mean_l Re(conj(f_l) G_l)``, the field
        response held at its zero-residual value (exact for ``field="linear"``)."""
        # Re(conj(f) G) = Re f Re G + Im f Im G, summed over charges: one contraction over the
        # 2 n_c real parts (an einsum: ~10x faster than broadcast products on CPU, measured).
        parts = torch.cat([fields.real, fields.imag], dim=1)                          # (N, 2 n_c, n_det)
        return torch.einsum("nqp,kqp->nkp", parts, self._G_real) * (2.0 / fields.shape[1])

    def jacobian(self, c: torch.Tensor) -> torch.Tensor:
        """Exact Jacobian ``dI/dc`` ``(N, n_total, n_det)`` of :meth:`images` at ``c`` ``(N, n_total)``
        radians: ``n_total`` propagations per residual (for tests and small systems)."""
        c = torch.as_tensor(c, device=self.device)
        f = self.fields(c)
        if self.field == "linear":
            return self.jacobian_frozen(f)
        phase = c.to(self.rdtype) @ self.modes_t
        u = torch.complex(torch.cos(phase), torch.sin(phase))                              # (N, n_sup)
        out = []
        for n in range(c.shape[0]):
            df = self.engine.detector_fields(1j * self.modes_t.to(self.dtype) * u[n][None]) * self._scale  # (n_total, n_c, n_det)
            out.append(2 * (f[n].conj()[None] * df).real.mean(dim=1))
        return torch.stack(out)

    # ---- units -------------------------------------------------------------------------------
    def radians(self, coeffs_m) -> torch.Tensor:
        """Modal coefficients ``(N, k)`` metres -> radians (the model's unit), float64 tensor."""
        return torch.as_tensor(np.asarray(coeffs_m, dtype=float) * self.phase_per_m, dtype=torch.float64,
                               device=self.device)
