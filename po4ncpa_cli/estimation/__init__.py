"""NCPA estimators: what turns focal-plane frames and the DM's known commands into an estimate of the
NCPA's modal coefficients, apart from any controller.

An estimator follows one small interface, batch first over ``B`` episodes:

* ``reset(episodes)``: new episodes start (DM flat, no frame seen), ``episodes`` ``(B,)`` their
  indices or None;
* ``update(frame, dm_command) -> estimate``: the frame ``(B, n_det)`` as observed (photons) and
  the DM's command during it ``(B, n_modes)`` metres; returns the estimate ``(B, n_total)``
  radians of the NCPA of that frame (float64 tensor, the DM's modes then the nuisance modes);
* ``set_calibration(dm_gains, flux_scale)``: the instrument as calibrated (the DM's gain per
  mode, the star's flux over the model's).

:mod:`.map_fit`: the maximum a-posteriori phase-diversity fit on an optical model
(:class:`~.map_fit.MapEstimator`), which the phase-diversity controller
(:mod:`po4ncpa_cli.agents.phase_diversity`) commands and the optical-model agent observes with.
:mod:`.learned`: a CNN trained in simulation on an optical model (:class:`~.learned.LearnedEstimator`),
updated on frames in raw contrast and the DM's shapes in radians, which the fit holds as its start,
its lead far from its basin, or its whole estimate. :mod:`.likelihood`: the frames' photon +
background likelihood, shared by the fit and the optical agent's calibration.
"""
