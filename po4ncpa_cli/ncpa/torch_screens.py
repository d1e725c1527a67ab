"""Batched NCPA screens for ``sim.engine=torch``: the tensors counterpart of :mod:`.screens`.

:class:`TorchNcpa` holds static and frozen-flow von Karman screens for B sub-environments on the
torch engine's aperture support, with the same spectral model and random numbers as HCIPy's
``FiniteAtmosphericLayer`` (:class:`SpectralScreenBox`). Units: OPD in metres.
"""

from __future__ import annotations

import math
import warnings

import hcipy
import numpy as np
import torch

from ..config.sections import NcpaSpec
from ..optics.torch_engine import SeparableMft, TorchEngine, as_tensor, separable_matmul
from .screens import cn_squared

#: Screens are synthesised in chunks of about this many spectral samples (bounds memory).
_DRAW_ELEMENTS = 1 << 22


def _keys_weights(f: float) -> tuple[float, float, float, float]:
    """Keys cubic-convolution weights (a = -1/2) of taps ``i-1, i, i+1, i+2`` at ``i + f``."""
    f2, f3 = f * f, f * f * f
    return (-0.5 * f3 + f2 - 0.5 * f, 1.5 * f3 - 2.5 * f2 + 1.0, -1.5 * f3 + 2.0 * f2 + 0.5 * f, 0.5 * f3 - 0.5 * f2)


class SpectralScreenBox:
    """Von Karman OPD screens on a box of pupil-sized pixels, HCIPy's two-band spectral model.

    This is HCIPy's ``SpectralNoiseFactoryMultiscale`` (what ``FiniteAtmosphericLayer`` uses)
    generalised to a rectangular box ``dims = (Mx, My)`` pixels: spatial frequencies
    ``|k| >= pi / (oversampling dx)`` on the FFT grid of the box (period = the box), lower ones on
    a finer grid of period ``max(oversampling N, M) dx`` per axis (``N`` pupil pixels), evaluated
    by an MFT. For the ``N x N`` pupil grid itself it is exactly HCIPy's generator and, fed the same
    ``numpy.random.Generator``, gives the same screen (tested; computed in the complex dtype that
    matches ``rdtype``: to ~1e-6 of the screen peak in complex64, ~1e-15 in complex128). Screens come out as OPD in metres,
    HCIPy's ``shaped`` order ``(My, Mx)``, before piston removal.
    """

    def __init__(self, grid, cn_squared: float, L0: float, oversampling: int, n_pupil: int, device, rdtype):
        self.grid = grid
        self.dims = tuple(int(d) for d in grid.dims)          # (Mx, My)
        self.shape = self.dims[::-1]                           # (My, Mx)
        self.device, self.rdtype = device, rdtype
        self.cdtype = torch.complex64 if rdtype == torch.float32 else torch.complex128
        psd = hcipy.power_spectral_density_von_karman(hcipy.fried_parameter_from_Cn_squared(cn_squared, 1), L0)
        delta = np.asarray(grid.delta, dtype=float)
        boundary = np.pi / (oversampling * delta[0])
        # High band: the FFT grid of the box.
        fft = hcipy.FastFourierTransform(grid)
        g1 = fft.output_grid
        c1 = np.sqrt(psd(g1) / g1.weights * (2 * np.pi) ** 2)
        c1[g1.as_('polar').r < boundary] = 0
        # HCIPy's backward FFT: ifftn(field / shift_input) / shift_output.
        c1 = c1 / fft.shift_input
        self.n1 = g1.size
        self.c1 = torch.as_tensor(np.asarray(c1).reshape(self.shape), dtype=self.cdtype, device=device)
        post = 1.0 if fft.shift_output is None else 1.0 / np.asarray(fft.shift_output).reshape(self.shape)
        self.post = torch.as_tensor(np.broadcast_to(post, self.shape).copy(), dtype=self.cdtype, device=device)
        # Low band: a finer grid covering |k| < boundary.
        period = np.maximum(oversampling * n_pupil, np.asarray(self.dims)) * delta
        d2 = 2 * np.pi / period
        k = np.ceil(2 * boundary / d2 - 1e-9).astype(int)
        k += k % 2
        g2 = hcipy.CartesianGrid(hcipy.RegularCoords(d2, k, d2 * (-k / 2)))
        c2 = np.sqrt(psd(g2) / g2.weights * (2 * np.pi) ** 2)
        c2[g2.as_('polar').r >= boundary] = 0
        self.n2 = g2.size
        self.shape2 = tuple(int(s) for s in g2.shape)
        self.c2 = torch.as_tensor(np.asarray(c2).reshape(self.shape2), dtype=self.cdtype, device=device)
        # HCIPy's MFT backward from the fine grid to the box, w_out M1^H G M2^H (only this is kept).
        mft = SeparableMft(hcipy.MatrixFourierTransform(grid, g2), device, self.cdtype)
        self.lo_left, self.lo_right = mft.M1h * mft.w_out, mft.M2h
        del mft
        self.g1, self.g2 = g1, g2

    def _phase(self, g, shift_m) -> torch.Tensor:
        kx, ky = g.separated_coords
        ph = np.exp(-1j * (np.asarray(ky)[:, None] * shift_m[1] + np.asarray(kx)[None, :] * shift_m[0]))
        return torch.as_tensor(ph, dtype=self.cdtype, device=self.device)

    def draw(self, rngs, shift_m=None) -> torch.Tensor:
        """One screen per ``numpy.random.Generator`` in ``rngs``: ``(len(rngs), My, Mx)`` OPD metres.

        Each generator is used exactly as HCIPy's ``SpectralNoiseFactoryMultiscale.make_random``
        uses it (high-band real, imaginary, then low-band real, imaginary normal deviates).
        ``shift_m`` ``(x, y)`` metres: the same screens translated by it (exact, by Fourier phases,
        as HCIPy's ``SpectralNoiseMultiscale.shift``), the reference for the frozen-flow tests.
        """
        c1, c2 = self.c1, self.c2
        if shift_m is not None:
            c1 = c1 * self._phase(self.g1, shift_m)
            c2 = c2 * self._phase(self.g2, shift_m)
        out = torch.empty((len(rngs),) + self.shape, dtype=self.rdtype, device=self.device)
        chunk = max(1, _DRAW_ELEMENTS // (self.n1 + self.n2))   # bounds the temporaries of long strips
        for k0 in range(0, len(rngs), chunk):
            part = rngs[k0:k0 + chunk]
            n1, n2 = self.n1, self.n2
            buf = np.empty((len(part), 2 * (n1 + n2)))
            for row, rng in zip(buf, part):  # HCIPy's order: high band re, im; low band re, im
                for a, b in ((0, n1), (n1, 2 * n1), (2 * n1, 2 * n1 + n2), (2 * n1 + n2, 2 * (n1 + n2))):
                    rng.standard_normal(out=row[a:b])
            t = torch.as_tensor(buf, device=self.device).to(self.rdtype)
            z1 = torch.complex(t[:, :n1], t[:, n1:2 * n1]).reshape((-1,) + self.shape)
            z2 = torch.complex(t[:, 2 * n1:2 * n1 + n2], t[:, 2 * n1 + n2:]).reshape((-1,) + self.shape2)
            hi = (torch.fft.ifft2(c1 * z1) * self.post).real
            lo = separable_matmul(c2 * z2, self.lo_left, self.lo_right).real
            # HCIPy's phase at a wavelength of 1 m is 2 pi OPD.
            out[k0:k0 + len(z1)] = (hi + lo) / (2 * np.pi)
        return out


class TorchNcpa:
    """The NCPA of ``B`` sub-environments as tensors: the batched counterpart of ``NcpaScreen``.

    ``opd`` / ``next_opd``: ``(B, n_support)`` OPD in metres on the engine's aperture support (its
    real dtype) of the current and the next frame; ``frame``: ``(B,)`` frame index within the episode. Piston removed
    (aperture-weighted) and rescaled to ``ncpa.target_rms_nm`` if set (one factor per episode,
    fixed at frame 0), exactly as :class:`po4ncpa_cli.ncpa.screens.NcpaScreen`.

    * static: :class:`SpectralScreenBox` on the pupil grid with the episode's generator, i.e. the
      very screen HCIPy's ``FiniteAtmosphericLayer`` gives for the same seed (to float rounding).
    * dynamic (frozen flow at ``ncpa.wind_speed_m_s`` towards ``ncpa.wind_direction_deg``): at
      reset, one long screen ("strip") covering the pupil's path over ``plan_frames`` frames is
      drawn with the same spectral model (low band of period ``oversampling D`` or the strip,
      whichever is longer); frame ``t`` is the strip at ``x - v t`` with sub-pixel shifts by
      Keys cubic convolution (the fraction is the same for every pixel, so it is four shifted
      slices per axis). HCIPy's ``InfiniteAtmosphericLayer`` instead extrudes rows
      autoregressively with a 5th-order spline shift; both have the static screens' statistics
      (validated in the tests). A sub-environment stepped beyond ``plan_frames`` continues on a
      fresh, independent strip (a jump; warned once): size ``plan_frames`` to the episode.

    Resets are queued and drawn in one batch when a screen is next read. Seeds: reset ``b`` with
    ``episode_seed(seed, episode, STREAM_NCPA)``, as ``NcpaScreen``.
    """

    def __init__(self, engine: TorchEngine, ncpa: NcpaSpec, frame_time_s: float, num_envs: int, plan_frames: int):
        optics = engine.optics
        self.engine, self.optics, self.spec = engine, optics, ncpa
        self.B = int(num_envs)
        self.device, self.rdtype = engine.device, engine.rdtype
        self.frame_time_s = float(frame_time_s)
        self.plan_frames = max(int(plan_frames), 1)
        self.N = int(optics.pupil_grid.shape[0])
        self.weights_t = engine.weights_t
        self._opd = torch.zeros((self.B, engine.n_support), dtype=self.rdtype, device=self.device)
        self._next = torch.zeros_like(self._opd)
        self.frame = np.zeros(self.B, dtype=np.int64)
        self.dynamic = np.zeros(self.B, dtype=bool)
        self.scale = np.ones(self.B)
        #: Incremented whenever ``opd`` may have changed (lets callers cache what they derive from it).
        self.version = 0
        self._pending: dict[int, np.random.Generator] = {}
        self._cn2, self._L0, self._os = cn_squared(ncpa), float(ncpa.L0_m), int(ncpa.oversampling)
        self._static_box = None
        self._strip_box = None
        self._strips = None          # (B, My, Mx) strips of the dynamic sub-environments
        self._strip_t0 = np.zeros(self.B, dtype=np.int64)
        self._strip_rng: list = [None] * self.B
        self._warned = False
        # Frozen flow: pupil shift per frame in pixels (x, y) and the strip layout.
        angle = math.radians(float(ncpa.wind_direction_deg))
        dx = np.asarray(optics.pupil_grid.delta, dtype=float)
        v = float(ncpa.wind_speed_m_s) * self.frame_time_s
        self.shift_px = np.array([v * math.cos(angle), v * math.sin(angle)]) / dx
        self.shift_px[np.abs(self.shift_px) < 1e-12] = 0.0
        travel = self.shift_px * self.plan_frames
        self._lead = np.ceil(np.maximum(travel, 0)).astype(int) + 2      # margin before the pupil (x, y)
        trail = np.ceil(np.maximum(-travel, 0)).astype(int) + 3
        self._strip_dims = (self.N + self._lead + trail).astype(int)     # (Mx, My)

    # ---- reading -------------------------------------------------------------------------
    @property
    def opd(self) -> torch.Tensor:
        self._flush()
        return self._opd

    @property
    def next_opd(self) -> torch.Tensor:
        self._flush()
        return self._next

    # ---- episodes ------------------------------------------------------------------------
    def reset(self, b: int, seed) -> None:
        """Queue a new independent screen for sub-environment ``b`` (frame 0)."""
        self._pending[b] = np.random.default_rng(seed)
        self.frame[b] = 0
        self.dynamic[b] = self.spec.mode == "dynamic"

    def set_static(self, b: int, opd) -> None:
        """Fix sub-environment ``b``'s NCPA to ``opd`` (``(npix,)`` or ``(n_support,)`` metres)."""
        self._pending.pop(b, None)
        self.dynamic[b] = False
        self.frame[b] = 0
        self._opd[b] = self._next[b] = self.engine.support_opd(as_tensor(opd, self.device, self.rdtype)[None])[0]
        self.version += 1

    def advance(self) -> None:
        """Every sub-environment moves to its next frame."""
        self._flush()
        self.frame += 1
        idx = np.flatnonzero(self.dynamic)
        if idx.size:  # static screens: next_opd is opd already
            self._opd.copy_(self._next)
            self._next[self._ix(idx)] = self._sample(idx, self.frame[idx] + 1)
            self.version += 1

    # ---- internals -----------------------------------------------------------------------
    def _ix(self, idx) -> torch.Tensor:
        """Sub-environment indices as a tensor on the device (for indexing device tensors)."""
        return torch.as_tensor(np.asarray(idx, dtype=np.int64).reshape(-1), device=self.device)

    def _remove_piston(self, opd: torch.Tensor) -> torch.Tensor:
        return opd - (opd @ self.weights_t)[:, None]

    def _rms(self, opd: torch.Tensor) -> torch.Tensor:
        return torch.sqrt(((opd - (opd @ self.weights_t)[:, None]) ** 2) @ self.weights_t)

    def _flush(self) -> None:
        if not self._pending:
            return
        items = sorted(self._pending.items())
        self._pending = {}
        self.version += 1
        idx = np.array([b for b, _ in items])
        rngs = [r for _, r in items]
        dyn = self.dynamic[idx]
        if (~dyn).any():
            if self._static_box is None:
                self._static_box = SpectralScreenBox(self.optics.pupil_grid, self._cn2, self._L0, self._os, self.N,
                                                     self.device, self.rdtype)
            sidx = idx[~dyn]
            full = self._static_box.draw([rngs[i] for i in np.flatnonzero(~dyn)]).reshape(len(sidx), -1)
            opd = self._remove_piston(full.index_select(1, self.engine.support_t))
            self._set_scaled(sidx, opd, opd)
        if dyn.any():
            didx = idx[dyn]
            self._new_strips(didx, [rngs[i] for i in np.flatnonzero(dyn)], np.zeros(len(didx), dtype=np.int64))
            opd = self._sample(didx, np.zeros(len(didx), dtype=np.int64), scaled=False)
            nxt = self._sample(didx, np.ones(len(didx), dtype=np.int64), scaled=False)
            self._set_scaled(didx, opd, nxt)

    def _set_scaled(self, idx, opd, nxt) -> None:
        scale = np.ones(len(idx))
        if self.spec.target_rms_nm is not None:
            scale = float(self.spec.target_rms_nm) * 1e-9 / self._rms(opd).double().cpu().numpy()
        self.scale[idx] = scale
        s = torch.as_tensor(scale, dtype=self.rdtype, device=self.device)[:, None]
        self._opd[self._ix(idx)] = opd * s
        self._next[self._ix(idx)] = nxt * s

    def _new_strips(self, idx, rngs, t0) -> None:
        if self._strip_box is None:
            mx, my = (int(d) for d in self._strip_dims)
            delta = np.asarray(self.optics.pupil_grid.delta, dtype=float)
            grid = hcipy.make_uniform_grid([mx, my], [mx * delta[0], my * delta[1]])
            self._strip_box = SpectralScreenBox(grid, self._cn2, self._L0, self._os, self.N, self.device, self.rdtype)
            self._strips = torch.zeros((self.B,) + self._strip_box.shape, dtype=self.rdtype, device=self.device)
        self._strips[self._ix(idx)] = self._strip_box.draw(rngs)
        self._strip_t0[idx] = t0
        for b, r in zip(idx, rngs):
            self._strip_rng[b] = r

    def _sample(self, idx, frames, scaled: bool = True) -> torch.Tensor:
        """Piston-removed (and, if ``scaled``, rescaled) OPD ``(len(idx), npix)`` at ``frames``."""
        idx, frames = np.asarray(idx), np.asarray(frames)
        rel = frames - self._strip_t0[idx]
        over = rel > self.plan_frames
        if over.any():
            if not self._warned:
                warnings.warn(f"frozen-flow NCPA stepped beyond its planned {self.plan_frames} frames: continuing on "
                              "a new independent screen (set sim.episode_steps to the episode length)", stacklevel=3)
                self._warned = True
            oidx = idx[over]
            self._new_strips(oidx, [self._strip_rng[b] for b in oidx], frames[over])
            rel = frames - self._strip_t0[idx]
        out = torch.empty((len(idx), self._opd.shape[1]), dtype=self.rdtype, device=self.device)
        for t in np.unique(rel):
            sel = np.flatnonzero(rel == t)
            out[self._ix(sel)] = self._window(idx[sel], int(t)).reshape(len(sel), -1).index_select(1, self.engine.support_t)
        out = self._remove_piston(out)
        if scaled:
            out = out * torch.as_tensor(self.scale[idx], dtype=self.rdtype, device=self.device)[:, None]
        return out

    def _window(self, idx, t: int) -> torch.Tensor:
        """Strip values at the pupil pixels shifted by ``-t shift_px``: ``(len(idx), N, N)``."""
        N = self.N
        pos = self._lead - self.shift_px * t                                     # strip index of pupil pixel 0 (x, y)
        taps = []
        s = self._strips
        for axis, p in ((2, pos[0]), (1, pos[1])):
            i0 = int(math.floor(p + 1e-9))
            f = float(p - i0)
            if f < 1e-9:
                s = s.narrow(axis, i0, N)
                taps.append(None)
            else:
                s = s.narrow(axis, i0 - 1, N + 3)       # a view: only the window is copied below
                taps.append(_keys_weights(f))
        idx = np.asarray(idx, dtype=np.int64).reshape(-1)
        if not (len(idx) == self.B and np.array_equal(idx, np.arange(self.B))):
            s = s.index_select(0, self._ix(idx))                                 # (b, <= N + 3, <= N + 3)
        for axis, w in zip((2, 1), taps):
            if w is not None:
                s = sum(wk * s.narrow(axis, k, N) for k, wk in enumerate(w))
        return s
