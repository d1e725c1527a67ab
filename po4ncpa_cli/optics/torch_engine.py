"""Batched PyTorch optics (``sim.engine=torch``), built from the HCIPy objects of an OpticalSystem.

HCIPy (:class:`po4ncpa_cli.optics.system.HcipyEngine`) stays the reference; this engine reproduces its
images for a batch of wavefronts at once, on CPU or GPU, in complex64 by default.

What is computed (same interface as ``HcipyEngine``)
-----------------------------------------------------
* ``science_images(opd)``: residual OPD ``(B, npix)`` metres -> detector images ``(B, ny, nx)``
  photons per pixel: pupil -> vortex (HCIPy's multi-scale ``VortexCoronagraph``) -> Lyot stop ->
  Fraunhofer propagation to the detector. VVC: the mean of the charge +l and -l images
  (unpolarised light, the two circular polarisations). ``none``: plain imaging.
* ``psf_images(opd)``: plain imaging, no focal mask and no Lyot stop.
* ``offaxis_psf_images(opd)``: through the Lyot stop, no focal mask.

All three accept a NumPy array (and return one) or a torch tensor (and return a tensor on the
engine's device).

How
---
The coronagraph is linear in the pupil field ``E = a A exp(2 pi i OPD / lambda)`` (``a`` the
photometric amplitude, ``A`` the aperture). For each charge ``l`` the pupil-to-detector map is
``M_l = G V_l``: ``V_l`` HCIPy's multi-scale vortex (:class:`MultiScaleVortex` holds its FFT
filter, MFT matrices and windowed masks and applies them batched, forward and exact adjoint) and
``G = D L`` the Lyot stop and the detector MFT (HCIPy's ``FraunhoferPropagator``), common to all
charges. The detector field is band-limited by the Lyot stop, so ``G``'s singular values fall
fast: at N = 128, 265 of the 1089 lie above ``rank_rtol = 1e-5`` of the largest. The top
eigenvectors ``U_r`` of ``G G^H`` (cheap from the separable MFT) span the detector fields, and
``W_l = U_r^H M_l`` (``r x n_support``, with ``a A`` and the pixel area folded in) follows from
``r`` adjoint propagations; then ``image = |U_r (W_l exp(i phi))|^2`` photons. All of this is
assembled once (complex128, a few seconds at N = 128, cached per process and optionally on disk,
see ``_load_or_build``) and applied in complex64.

Cost per frame and charge at N = 128: ``r (n_support + n_det)`` = 265 x (11984 + 1089) = 3.5 M
complex multiply-adds (``"lowrank"``, default), against 13 M for the dense operator
(``"dense"``) and ~17.5 M for the batched multi-scale transforms (``"transforms"``). Measured
(``python -m po4ncpa_cli.tools.bench --methods``: one thread, batch 64, shared 2-core machine at load
average ~7, so absolute figures are inflated), ms per frame, SVC / VVC: lowrank 1.2 / 1.9,
dense 2.9 / 7.0 (and 23 / 61 s to build), transforms 10.8 / 20.2, HCIPy 19 / 41; in a quieter
moment lowrank ran at 0.45 ms (SVC). Without coronagraph the plain and Lyot images use the
separable detector MFT directly, which is cheapest.

The batched NCPA screens that go with it live in :mod:`po4ncpa_cli.ncpa.torch_screens`.

Units: OPD in metres, phase in radians, images in photons per pixel per frame.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
from contextlib import contextmanager
from typing import Optional

import hcipy
import numpy as np
import torch

from ..config.sections import SimSpec
from ..errors import first_line

#: Complex dtype of the per-frame arithmetic (operator construction is done in complex128).
DEFAULT_DTYPE = torch.complex64
#: Default relative singular-value cut-off of the low-rank operator (see ``TorchEngine``) and
#: method: ``sim.torch_rank_rtol`` and ``sim.torch_method``'s (:class:`~po4ncpa_cli.config.sections.SimSpec`).
DEFAULT_RANK_RTOL = SimSpec.torch_rank_rtol
DEFAULT_METHOD = SimSpec.torch_method

_REAL_OF = {torch.complex64: torch.float32, torch.complex128: torch.float64}


def as_tensor(x, device, dtype) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


@contextmanager
def _threads(n: Optional[int]):
    """Temporarily run torch's CPU kernels on ``n`` threads (``None``: leave as is)."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def separable_matmul(E: torch.Tensor, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """``left @ E @ right`` for a batch ``E (B, ny, nx)``, ``left (Ky, ny)``, ``right (nx, Kx)``.

    Written as two flat 2-D matmuls (fastest on CPU BLAS); returns ``(B, Ky, Kx)``.
    """
    B, ny, nx = E.shape
    t = (E.reshape(B * ny, nx) @ right).reshape(B, ny, -1)             # (B, ny, Kx)
    kx = t.shape[-1]
    t = t.transpose(1, 2).reshape(B * kx, ny) @ left.transpose(0, 1)  # (B*Kx, Ky)
    return t.reshape(B, kx, -1).transpose(1, 2)


class SeparableMft:
    """HCIPy's ``MatrixFourierTransform`` as torch matrices: ``forward(E) = w_in M1 E M2``.

    ``E`` is ``(B, ny, nx)`` (HCIPy's ``shaped`` order, y first); ``backward(G)`` is HCIPy's
    ``w_out M1^H G M2^H``; ``adjoint(G)`` the exact adjoint of ``forward``.
    """

    def __init__(self, mft: "hcipy.MatrixFourierTransform", device, dtype):
        mft._compute_matrices(np.complex128)
        w_in, w_out = np.asarray(mft.weights_input), np.asarray(mft.weights_output)
        if w_in.ndim or w_out.ndim:
            raise ValueError("only grids with uniform weights are supported")
        self.w_in, self.w_out = float(w_in), float(w_out)
        self.M1 = torch.as_tensor(np.array(mft.M1), dtype=dtype, device=device)
        self.M2 = torch.as_tensor(np.array(mft.M2), dtype=dtype, device=device)
        self.M1h = self.M1.conj().T.contiguous()
        self.M2h = self.M2.conj().T.contiguous()
        self.shape_in = tuple(int(s) for s in mft.input_grid.shape)
        self.shape_out = tuple(int(s) for s in mft.output_grid.shape)

    def forward(self, E, scale=1.0):
        return separable_matmul(E, self.M1, self.M2) * (scale * self.w_in)

    def adjoint(self, G, scale=1.0):
        return separable_matmul(G, self.M1h, self.M2h) * (np.conj(scale) * self.w_in)

    def backward(self, G, scale=1.0):
        return separable_matmul(G, self.M1h, self.M2h) * (scale * self.w_out)


class MultiScaleVortex:
    """HCIPy's multi-scale ``VortexCoronagraph`` (pupil -> Lyot plane), batched in torch.

    Level 0 is HCIPy's ``FourierFilter`` (zero-padded FFT, focal mask, inverse FFT, crop); each
    further level ``i`` is the MFT to HCIPy's finer focal grid, the windowed focal mask, and the
    MFT back (HCIPy's ``FraunhoferPropagator`` at wavelength 1, whose ``1/(i f lambda)`` factors
    cancel between its forward and backward). ``forward`` and ``adjoint`` act on pupil fields
    ``(B, N, N)``; the adjoint is exact (tested), which builds the dense operator cheaply.
    """

    def __init__(self, vortex: "hcipy.VortexCoronagraph", pupil_grid, device, dtype):
        self.shape = tuple(int(s) for s in pupil_grid.shape)
        ff = vortex.props[0]
        self.internal_shape = tuple(int(s) for s in ff.internal_grid.shape)
        self.cutout = ff.cutout
        tf0 = np.fft.ifftshift(np.asarray(vortex.focal_masks[0]).reshape(self.internal_shape))
        self.tf0 = torch.as_tensor(tf0, dtype=dtype, device=device)
        self.levels = []
        for prop, mask in zip(vortex.props[1:], vortex.focal_masks[1:]):
            inst = prop.get_instance_data(pupil_grid, None, 1.0)
            ft = inst.fourier_transform
            if not isinstance(ft, hcipy.MatrixFourierTransform):
                ft = hcipy.MatrixFourierTransform(pupil_grid, inst.uv_grid)
            mft = SeparableMft(ft, device, dtype)
            m = torch.as_tensor(np.asarray(mask).reshape(mft.shape_out), dtype=dtype, device=device)
            self.levels.append((mft, m))

    def _filter(self, E, tf):
        B = E.shape[0]
        pad = torch.zeros((B,) + self.internal_shape, dtype=E.dtype, device=E.device)
        pad[(slice(None),) + tuple(self.cutout)] = E
        f = torch.fft.ifft2(torch.fft.fft2(pad) * tf)
        return f[(slice(None),) + tuple(self.cutout)]

    def forward(self, E: torch.Tensor) -> torch.Tensor:
        """Lyot-plane field ``(B, N, N)`` (before the stop) of pupil fields ``E (B, N, N)``."""
        out = self._filter(E, self.tf0)
        for mft, m in self.levels:
            out = out + mft.backward(mft.forward(E) * m)
        return out

    def adjoint(self, G: torch.Tensor) -> torch.Tensor:
        """Exact adjoint of :meth:`forward` (Lyot plane -> pupil), ``(B, N, N)``."""
        out = self._filter(G, self.tf0.conj())
        for mft, m in self.levels:
            c = mft.w_in * mft.w_out
            out = out + separable_matmul(separable_matmul(G, mft.M1, mft.M2) * m.conj(), mft.M1h, mft.M2h) * c
        return out


#: Operators built in this process, keyed by the optical configuration (a few seconds each at
#: N = 128, tens of MB): engines of the same system share them.
_OPERATORS: dict = {}
_OPERATOR_CACHE_SIZE = 4
_CACHE_FORMAT = 2


def _fingerprint(optics) -> str:
    """What determines the optics: the telescope, coronagraph, camera and DM records."""
    return "\n".join(repr(getattr(optics, k)) for k in ("telescope", "coronagraph", "camera", "dm"))


class TorchEngine:
    """Batched propagation engine; see the module docstring (and :mod:`po4ncpa_cli.optics.engines`
    for the interface it shares with the HCIPy reference).

    OPD inputs are ``(B, npix)`` metres on the pupil grid or ``(B, n_support)`` on the aperture
    support only (``support``: the pixels where the aperture transmits; nothing outside it reaches
    the detector or enters the aperture-weighted figures). The batched simulator keeps its state on
    the support.

    Parameters
    ----------
    optics : OpticalSystem
        The HCIPy system whose objects (grids, aperture, Lyot stop, vortices, detector
        propagator, modes) define everything computed here.
    device : str or torch.device
        Where tensors live (``"cpu"``, ``"cuda"``; see :func:`po4ncpa_cli.devices.resolve_device`).
    dtype : torch.dtype
        Complex dtype of the per-frame arithmetic (``torch.complex64`` default, or complex128);
        the real dtype (OPD, modes, screens) follows it (float32 or float64).
    method : {"lowrank", "dense", "transforms"}
        How the coronagraphic image is computed (identical physics, different cost).
    rank_rtol : float
        ``lowrank`` keeps the detector-field basis vectors whose singular value is at least
        ``rank_rtol`` times the largest (rank 265 at the default 1e-5, of 1089). The discarded
        field is below ``rank_rtol`` times the unaberrated PSF-peak field, i.e. images change by
        less than ~``2 rank_rtol`` of the PSF peak; measured at N = 128 on screens up to six times
        the nominal NCPA (Strehl down to 1 %): 1.4e-8 (1e-4: 1.1e-7, rank 232; 1e-6: 2.7e-9,
        rank 302; 1e-7: 1.2e-10, rank 339), below complex64 rounding (1.4e-7 of the peak).
    """

    name = "torch"

    def __init__(self, optics, device="cpu", dtype=DEFAULT_DTYPE, method: str = DEFAULT_METHOD,
                 rank_rtol: float = DEFAULT_RANK_RTOL):
        if method not in ("lowrank", "dense", "transforms"):
            raise ValueError(f"method={method!r} is not allowed: must be one of lowrank, dense, transforms")
        self.optics = optics
        self.device = torch.device(device)
        self.dtype = dtype
        self.rdtype = _REAL_OF[dtype]
        self.method = method
        self.rank_rtol = float(rank_rtol)
        self.kind = str(optics.coronagraph.type)
        self.charges = optics.vortex_charges
        self.shape = tuple(int(s) for s in optics.pupil_grid.shape)
        self.npix = int(optics.pupil_grid.size)
        self.image_shape = optics.image_shape
        self.wavelength_m = optics.wavelength_m
        self.phase_per_m = 2 * math.pi / self.wavelength_m

        aperture = np.asarray(optics.aperture, dtype=float)
        self.support = np.flatnonzero(aperture > 0)
        self.n_support = int(self.support.size)
        self.support_t = torch.as_tensor(self.support, device=self.device)
        # Field amplitude on the support, sqrt(photons) per pupil pixel (HCIPy Wavefront units).
        self._amp_np = optics.field_amplitude * aperture[self.support]
        self.amp_t = torch.as_tensor(self._amp_np, dtype=self.rdtype, device=self.device)
        self.lyot_t = torch.as_tensor(np.asarray(optics.lyot_stop, dtype=float).reshape(self.shape), dtype=dtype,
                                      device=self.device)
        modes = np.asarray(optics.modes)[:, self.support]
        weights = np.asarray(optics.pupil_weights)[self.support]
        self.modes_t = torch.as_tensor(modes, dtype=self.rdtype, device=self.device)            # (n_modes, n_sup)
        self._proj_t = torch.as_tensor((modes * weights).T.copy(), dtype=self.rdtype, device=self.device)
        self.weights_t = torch.as_tensor(weights, dtype=self.rdtype, device=self.device)

        # Detector: HCIPy's FraunhoferPropagator at the science wavelength. Power = |E|^2 times
        # the detector pixel area (rad^2), whose square root is folded into the field scale.
        inst = hcipy.FraunhoferPropagator(optics.pupil_grid, optics.focal_grid).get_instance_data(
            optics.pupil_grid, None, self.wavelength_m)
        ft = inst.fourier_transform
        if not isinstance(ft, hcipy.MatrixFourierTransform):
            ft = hcipy.MatrixFourierTransform(optics.pupil_grid, inst.uv_grid)
        self._det_mft = ft
        area = np.asarray(optics.focal_grid.weights)
        area = float(area if area.ndim == 0 else area.mean())
        self._det_scale = complex(inst.norm_factor) * math.sqrt(area)
        self._det = SeparableMft(ft, self.device, dtype)

        self._last_phasor = None
        self.vortices = [self._vortex(c, dtype) for c in self.charges] if method == "transforms" else []
        self.rank = None
        if self.charges and method != "transforms":
            key = (_fingerprint(optics), str(self.device), str(dtype), method, self.rank_rtol)
            if key not in _OPERATORS:
                while len(_OPERATORS) >= _OPERATOR_CACHE_SIZE:
                    _OPERATORS.pop(next(iter(_OPERATORS)))
                _OPERATORS[key] = self._load_or_build(key)
            self.rank, self.singular_values, self._right, self._left = _OPERATORS[key]

    def _vortex(self, charge: int, dtype) -> MultiScaleVortex:
        q = int(self.optics.coronagraph.vortex_q)
        return MultiScaleVortex(hcipy.VortexCoronagraph(self.optics.pupil_grid, charge, q=q), self.optics.pupil_grid,
                                self.device, dtype)

    # ---- OPD, pupil field -----------------------------------------------------------------
    def support_opd(self, opd) -> torch.Tensor:
        """OPD ``(B, npix)`` or ``(B, n_support)`` metres -> ``(B, n_support)`` tensor (real dtype)."""
        t = as_tensor(opd, self.device, self.rdtype)
        t = t.reshape(-1, t.shape[-1]) if t.ndim != 2 else t
        if t.shape[-1] == self.n_support:
            return t
        if t.shape[-1] != self.npix:
            raise ValueError(f"OPD has {t.shape[-1]} pixels; expected {self.npix} (pupil grid) or {self.n_support} (support)")
        return t.index_select(1, self.support_t)

    def full_opd(self, opd_support: torch.Tensor) -> torch.Tensor:
        """Support OPD ``(B, n_support)`` -> pupil grid ``(B, npix)``, zero where the aperture is 0."""
        out = torch.zeros((opd_support.shape[0], self.npix), dtype=opd_support.dtype, device=opd_support.device)
        return out.index_copy_(1, self.support_t, opd_support)

    def select(self, x: torch.Tensor, envs) -> torch.Tensor:
        """Rows ``envs`` (NumPy indices) of a batch tensor."""
        return x.index_select(0, torch.as_tensor(np.asarray(envs, dtype=np.int64).reshape(-1), device=self.device))

    def repeat(self, x: torch.Tensor, k: int) -> torch.Tensor:
        """Each row of a batch tensor ``k`` times in a row."""
        return x.repeat_interleave(k, 0)

    @staticmethod
    def numpy(x) -> np.ndarray:
        """A tensor (or array) as a float64 NumPy array."""
        if hasattr(x, "detach"):
            x = x.detach().cpu().numpy()
        return np.asarray(x, dtype=np.float64)

    def unit_phasor(self, opd_s: torch.Tensor) -> torch.Tensor:
        """``exp(2 pi i OPD / lambda)`` of support OPDs ``(B, n_support)`` -> complex ``(B, n_support)``.

        The last result is kept: the simulator asks for the image, the Strehl and (in the
        evaluation) the PSF of the same residual tensor, which then costs one phasor, not three.
        """
        last = self._last_phasor
        if last is not None and last[0] is opd_s and last[1] == opd_s._version:
            return last[2]
        phase = opd_s * self.phase_per_m
        # cos, sin, complex: ~6x faster than torch.polar on CPU (measured, float32, 64 x 12k).
        u = torch.complex(torch.cos(phase), torch.sin(phase)).to(self.dtype)
        self._last_phasor = (opd_s, opd_s._version, u)
        return u

    def pupil_field(self, opd, amplitude=None) -> torch.Tensor:
        """Pupil field ``(B, N, N)`` complex, sqrt(photons) per pixel (as ``optics.pupil_field``);
        ``amplitude``: the relative pupil amplitude ``(B, npix)`` or ``(B, n_support)``, or None."""
        u = self.unit_phasor(self.support_opd(opd)) * self.amp_t
        if amplitude is not None:
            u = u * self.support_opd(amplitude)
        E = torch.zeros((u.shape[0], self.npix), dtype=self.dtype, device=self.device)
        return E.index_copy_(1, self.support_t, u).reshape((-1,) + self.shape)

    # ---- modal algebra and per-frame figures (tensors, batch first) ------------------------
    def opd_from_coeffs(self, coeffs) -> torch.Tensor:
        """Modal coefficients ``(B, n_modes)`` metres -> support OPD ``(B, n_support)`` metres."""
        return as_tensor(coeffs, self.device, self.rdtype) @ self.modes_t

    def residual(self, ncpa_s: torch.Tensor, dm_coeffs) -> torch.Tensor:
        """NCPA (support, ``(B, n_support)`` metres) minus the DM's OPD for ``dm_coeffs`` ``(B, n_modes)``."""
        return torch.addmm(ncpa_s, as_tensor(dm_coeffs, self.device, self.rdtype), self.modes_t, alpha=-1)

    def project(self, opd) -> torch.Tensor:
        """Weighted least-squares modal fit of an OPD -> ``(B, n_modes)`` metres."""
        return self.support_opd(opd) @ self._proj_t

    def rms(self, opd) -> torch.Tensor:
        """Piston-removed aperture-weighted RMS of an OPD -> ``(B,)`` metres."""
        opd = self.support_opd(opd)
        mean = opd @ self.weights_t
        return torch.sqrt(torch.clamp(((opd - mean[:, None]) ** 2) @ self.weights_t, min=0))

    def strehl(self, opd) -> torch.Tensor:
        """Exact Strehl ``|sum A e^{i phi}|^2 / (sum A)^2`` of an OPD -> ``(B,)``."""
        u = self.unit_phasor(self.support_opd(opd))
        # torch's pairwise sum: ~1e-7 relative in complex64 (a BLAS dot product is ~1e-6 here).
        s = (u * self.amp_t).sum(dim=-1)
        return s.abs() ** 2 / self.amp_t.sum() ** 2

    # ---- detector ------------------------------------------------------------------------
    def _detect(self, E: torch.Tensor) -> torch.Tensor:
        """Photons per detector pixel ``(B, ny, nx)`` of pupil-grid fields ``E (B, N, N)``."""
        f = self._det.forward(E, self._det_scale)
        return f.real ** 2 + f.imag ** 2

    # ---- operators -----------------------------------------------------------------------
    def _load_or_build(self, key):
        """Build the operators, or read them from ``$PO4NCPA_OPERATOR_CACHE`` if that is set.

        The disk cache is opt-in (``make bench`` points it at a temporary directory so that its
        subprocesses build each system once); files are keyed by a hash of the optics records, the
        method, dtype, rank cut-off and the HCIPy and torch versions. A cache file that cannot be
        read back as four tensors (truncated, corrupt, foreign) is rebuilt and replaced, with a
        line on stderr; it is read with ``weights_only=True``, so no code in it ever runs.
        """
        folder = os.environ.get("PO4NCPA_OPERATOR_CACHE")
        if not folder:
            return self._build_operators()
        digest = hashlib.sha256(repr(key[:1] + key[2:] + (hcipy.__version__, torch.__version__, _CACHE_FORMAT))
                                .encode()).hexdigest()[:24]
        path = os.path.join(folder, f"operator-{digest}.pt")
        if os.path.exists(path):
            try:
                r, sv, right, left = torch.load(path, map_location=self.device, weights_only=True)  # tensors only
                if not all(isinstance(t, torch.Tensor) for t in (sv, right, left)) or not isinstance(r, int):
                    raise ValueError("not the four entries of an operator")
                return r, sv.numpy(), right, left
            except Exception as exc:  # anything in a bad cache file: it is only a cache
                print(f"po4ncpa: operator cache {path} is unreadable ({first_line(exc)[:120]}); rebuilding it",
                      file=sys.stderr)
        out = self._build_operators()
        os.makedirs(folder, exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp"
        torch.save((out[0], torch.from_numpy(out[1]), out[2].cpu(), out[3].cpu()), tmp)
        os.replace(tmp, path)
        return out

    def _build_operators(self):
        """Assemble the per-charge pupil-to-detector operators (in complex128).

        ``G = D L`` (Lyot plane -> detector) is common to all charges and ``M_l = G V_l``, so
        the range of every ``M_l`` lies in that of ``G``. Its Gram matrix ``G G^H``
        ``(n_det, n_det)`` is cheap from the separable detector MFT; its eigenvectors ``U`` with
        ``sigma >= rank_rtol sigma_1`` (all of them for ``dense``) span the detector fields, and
        ``W_l = U^H M_l`` follows from ``r`` adjoint propagations ``V_l^H G^H U``. A frame is then
        ``f_l = U (W_l a exp(i phi))``.
        """
        c128 = torch.complex128
        det = SeparableMft(self._det_mft, self.device, c128)
        s = self._det_scale * det.w_in
        L = self.lyot_t.to(c128)
        L2 = (L.real ** 2).to(c128)
        T = torch.einsum("yx,xq,xr->yqr", L2, det.M2, det.M2.conj())
        gram = torch.einsum("py,sy,yqr->pqsr", det.M1, det.M1.conj(), T) * abs(s) ** 2
        n_det = self.image_shape[0] * self.image_shape[1]
        with _threads(1 if self.device.type == "cpu" else None):
            # One thread: LAPACK's Hermitian eigensolver is several times slower with two
            # threads on a shared 2-core machine, and barely faster on an idle one.
            evals, evecs = torch.linalg.eigh(gram.reshape(n_det, n_det))
        evals, evecs = evals.flip(0), evecs.flip(1)
        sigma = evals.clamp(min=0).sqrt()
        r = n_det if self.method == "dense" else int((sigma >= self.rank_rtol * sigma[0]).sum())
        U = evecs[:, :r]                                                        # (n_det, r)
        lyot_fields = det.adjoint(U.T.reshape((r,) + self.image_shape), self._det_scale) * L
        amp = torch.as_tensor(self._amp_np, dtype=torch.float64, device=self.device)
        rights = []
        for c in self.charges:
            vortex = self._vortex(c, c128)
            Z = torch.cat([vortex.adjoint(lyot_fields[k:k + 16]) for k in range(0, r, 16)])  # (r, N, N) = W^H
            rights.append(Z.reshape(r, -1).index_select(1, self.support_t).conj().T * amp[:, None])  # (n_sup, r)
        right = torch.cat(rights, dim=1).to(self.dtype).contiguous()                       # (n_sup, n_c r)
        left = U.T.to(self.dtype).contiguous()                                              # (r, n_det)
        return r, sigma.cpu().numpy(), right, left

    def detector_fields(self, phasor_s: torch.Tensor) -> torch.Tensor:
        """Science-detector fields ``(B, n_c, n_det)`` complex, sqrt(photons) per pixel, of relative
        pupil fields ``phasor_s`` ``(B, n_support)`` complex (``exp(i phi)`` times the relative
        amplitude; 1 is the unaberrated pupil): one field per vortex charge (``n_c = 1`` without
        coronagraph). The map is linear in ``phasor_s``; the science image is the mean over charges
        of ``|field|^2``. This is the one place the coronagraph's operators are applied: the
        engine's images and :class:`po4ncpa_cli.optics.model.OpticalModel` both call it.
        """
        B, nc = phasor_s.shape[0], max(len(self.charges), 1)
        if not self.charges or self.method == "transforms":
            u = phasor_s * self.amp_t
            E = torch.zeros((B, self.npix), dtype=self.dtype, device=self.device)
            E = E.index_copy_(1, self.support_t, u.to(self.dtype)).reshape((-1,) + self.shape)
            if not self.charges:
                return self._det.forward(E, self._det_scale).reshape(B, 1, -1)
            return torch.stack([self._det.forward(v.forward(E) * self.lyot_t, self._det_scale).reshape(B, -1)
                                for v in self.vortices], dim=1)
        y = phasor_s.to(self.dtype) @ self._right                              # (B, n_c r)
        return (y.reshape(B * nc, self.rank) @ self._left).reshape(B, nc, -1)   # (B, n_c, n_det)

    def _coronagraph_images(self, opd_s: torch.Tensor, amp_s: Optional[torch.Tensor] = None) -> torch.Tensor:
        u = self.unit_phasor(opd_s)
        f = self.detector_fields(u if amp_s is None else u * amp_s)
        img = (f.real ** 2 + f.imag ** 2).sum(dim=1)
        return (img / f.shape[1]).reshape((opd_s.shape[0],) + self.image_shape)

    # ---- public interface ----------------------------------------------------------------
    def _run(self, fn, residual_opd, amplitude):
        as_numpy = not isinstance(residual_opd, torch.Tensor)
        with torch.no_grad():
            out = fn(self.support_opd(residual_opd), None if amplitude is None else self.support_opd(amplitude))
        return out.cpu().numpy().astype(np.float64) if as_numpy else out

    # Each takes ``amplitude``: the relative pupil amplitude of each wavefront, ``(B, npix)`` or
    # ``(B, n_support)`` (pupil amplitude errors; None: nominal).
    def science_images(self, residual_opd, amplitude=None):
        """Detector images ``(B, ny, nx)`` photons of residual OPDs (metres)."""
        if not self.charges:
            return self.psf_images(residual_opd, amplitude)
        return self._run(self._coronagraph_images, residual_opd, amplitude)

    def psf_images(self, residual_opd, amplitude=None):
        """Plain images (no focal mask, no Lyot stop), ``(B, ny, nx)`` photons."""
        return self._run(lambda o, a: self._detect(self.pupil_field(o, a)), residual_opd, amplitude)

    def offaxis_psf_images(self, residual_opd, amplitude=None):
        """Images through the Lyot stop without focal mask, ``(B, ny, nx)`` photons."""
        if not self.charges:
            return self.psf_images(residual_opd, amplitude)
        return self._run(lambda o, a: self._detect(self.pupil_field(o, a) * self.lyot_t), residual_opd, amplitude)
