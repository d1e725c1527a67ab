"""NCPA estimators: what turns focal-plane frames and the DM's known shapes into an estimate of the
NCPA's modal coefficients, apart from any controller.

An estimator follows one small interface, batch first over ``B`` episodes:

* ``reset()``: new episodes start (no frame seen);
* ``update(frame, dm_shape) -> estimate``: the frame ``(B, n_det)`` in raw contrast (photons minus
  the background's mean, over the star's off-axis peak) and the DM's shape during it ``(B,
  n_total)`` radians per modelled mode; returns the estimate ``(B, n_total)`` radians of the NCPA
  of that frame (float64 tensor).

:mod:`.learned`: a CNN trained in simulation on an optical model (:class:`~.learned.LearnedEstimator`).
The maximum a-posteriori fit of the phase-diversity controller
(:mod:`po4ncpa_cli.agents.phase_diversity`) holds one as the start of its fit, or commands it alone.
"""
