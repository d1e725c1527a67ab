"""The time-averaged images of an evaluation as FITS files (what VIP, pyKLIP and DS9 open).

``po4ncpa report`` (and so ``po4ncpa evaluate``, whose report it is) writes, for each controller
of an evaluation, into ``<eval dir>/fits/``:

* ``<controller>_coronagraphic.fits``: the noise-free coronagraphic science image (no
  background), mean over every retained frame of every episode;
* ``<controller>_psf.fits``: the noise-free non-coronagraphic PSF, the same mean (the image whose
  peak gives ``strehl_percent``).

Each is one primary HDU, ``(ny, nx)`` float64, photons per pixel per frame (``BUNIT = 'photon'``,
``EXPTIME`` the frame time), row 0 the most negative y (FITS pixel (1, 1) bottom left, as DS9
shows it and as the reports draw it), with a linear WCS of offsets from the optical axis in
arcsec and the keywords of :func:`fits_header`. Only the evaluation's files are read
(``summary.json`` and the episode files), so an evaluation of any schema version gets them.
Written through :mod:`astropy.io.fits`, atomically.
"""

from __future__ import annotations

import sys
import textwrap
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Mapping, Optional

from ..io.provenance import PAPER_REFERENCE, git_commit, software_version
from ..io.storage import ORIENTATION, read_attrs
from ..io.files import atomic_path
from .document import fits_text, fits_value
from .figures import controller_order, label, read_episode_images

#: Where the FITS files of an evaluation go, inside its directory.
FITS_DIR = "fits"
#: INSTRUME's comment for each coronagraph (``summary["coronagraph"]``).
INSTRUMENT = {"svc": "scalar vortex coronagraph + Lyot stop", "vvc": "vector vortex coronagraph + Lyot stop",
              "none": "no coronagraph, Lyot stop"}
#: File suffix -> (episode-file dataset averaged, IMAGETYP, what it is).
IMAGES = {
    "coronagraphic": ("mean_image_noiseless", "coronagraphic", "noise-free, no background, mean of frames"),
    "psf": ("mean_psf", "psf", "no coronagraph, noise-free, mean of frames"),
}
ARCSEC_PER_MAS = 1e-3


def fits_header(summary: Mapping[str, Any], attrs: Mapping[str, Any], controller: str, kind: str,
                shape: tuple[int, int], changed: Optional[dict[str, tuple[Any, Any]]] = None):
    """The header of one image: ``summary`` (summary.json), ``attrs`` (its episode file's root
    attributes), ``kind`` a key of :data:`IMAGES`, ``shape`` ``(ny, nx)``. Every value and comment
    through :func:`~.document.fits_value` / :func:`~.document.fits_text` (printable ASCII; NaN and
    infinity undefined); ``changed``, when given, gets ``key: (value, as written)`` for each value
    written otherwise than it is."""
    from astropy.io import fits
    from astropy.wcs import WCS

    entry = summary["controllers"][controller]
    cfg = summary["config"]
    tel = cfg["telescope"]
    frame_s = float(attrs["frame_time_s"])
    pixel_arcsec = float(attrs["pixel_scale_mas"]) * ARCSEC_PER_MAS
    ny, nx = shape
    wcs = WCS(naxis=2)
    wcs.wcs.ctype = ["XOFFSET", "YOFFSET"]      # linear offsets from the optical axis (no sky position)
    wcs.wcs.cunit = ["arcsec", "arcsec"]
    # The detector grid is symmetric about the optical axis: it sits at the middle pixel (1-based).
    wcs.wcs.crpix = [(nx + 1) / 2, (ny + 1) / 2]
    wcs.wcs.cdelt = [pixel_arcsec, pixel_arcsec]
    wcs.wcs.crval = [0.0, 0.0]
    header = fits.Header()
    cards = [
        ("BUNIT", "photon", "photons per pixel per frame of EXPTIME s"),
        ("EXPTIME", frame_s, "[s] exposure of one frame: values are per frame"),
        ("NFRAMES", int(entry["retained_frames"]), "retained frames averaged (all episodes)"),
        ("TOTEXP", frame_s * int(entry["retained_frames"]), "[s] NFRAMES * EXPTIME"),
        ("WAVELNTH", float(attrs["wavelength_m"]), "[m] wavelength (monochromatic)"),
        ("WAVEUNIT", "m", "unit of WAVELNTH"),
        ("TELESCOP", "ELT" if tel["segmented"] else "circular aperture", "simulated pupil"),
        ("TELCONF", str(tel.get("name", "")), "po4ncpa telescope config"),
        ("DIAMETER", float(attrs["diameter_m"]), "[m] telescope diameter D"),
        ("INSTRUME", "METIS-like (simulated)", INSTRUMENT.get(str(summary["coronagraph"]), "coronagraph")),
        ("DATE", datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S"), "[UTC] file creation"),
        ("IMAGETYP", IMAGES[kind][1], IMAGES[kind][2]),
        ("CONTROL", controller, label(controller)),
        ("CORONAGR", str(summary["coronagraph"]), "svc, vvc or none"),
        ("NCPAMODE", str(summary["ncpa_mode"]), "static or dynamic NCPA"),
        ("EPISODES", int(entry["episodes"]), "episodes averaged"),
        ("DISCARD", int(summary["protocol"]["discard"]), "first frames of each episode left out"),
        ("EVALSEED", int(summary["protocol"]["seed"]), "seed of the evaluation screens and noise"),
        ("FIRSTEP", int(summary["protocol"]["first_episode"]), "index of the first episode"),
        ("PIXSCALE", pixel_arcsec, "[arcsec/pixel]"),
        ("PIXSCLD", float(attrs["pixel_scale_lambda_d"]), "[lambda/D per pixel]"),
        ("LAMBDAD", float(attrs["lambda_over_d_mas"]), "[mas] lambda/D"),
        ("OFFAXPK", float(attrs["offaxis_peak_photons"]), "[photon] off-axis peak: contrast = data/OFFAXPK"),
        ("STREHL", float(entry["strehl_percent"]), "[%] Strehl of the time-averaged PSF"),
        ("CREATOR", f"po4ncpa {software_version()}", "software that wrote this file"),
        ("GITCOMMT", git_commit() or "unknown", "po4ncpa git commit"),
    ]
    for key, value, comment in cards:
        shown, comment = fits_value(value), fits_text(comment)
        if changed is not None and shown is not value and shown != value:
            changed.setdefault(key, (value, shown))
        # A comment fills what the 80-character card leaves (astropy would truncate it, warning).
        room = 80 - (len(fits.Card(key, shown, "x").image.rstrip()) - 1)
        header.append(fits.Card(key, shown, comment[:max(room, 0)]))
    header.update(wcs.to_header())
    for key in ("LATPOLE", "MJDREF"):  # what astropy.wcs adds for any WCS; meaningless for offsets
        header.remove(key, ignore_missing=True)
    header["REFERENC"] = PAPER_REFERENCE
    for line in textwrap.wrap(ORIENTATION, 72) + ["Raw contrast of the coronagraphic image: data / OFFAXPK."]:
        header.add_comment(line)
    return header


def write_fits(eval_dir: Path, summary: Mapping[str, Any]) -> list[Path]:
    """Write ``<eval dir>/fits/<controller>_{coronagraphic,psf}.fits`` for every controller of
    ``summary``; their paths, controllers in evaluation order."""
    from astropy.io import fits

    eval_dir = Path(eval_dir)
    written, changed = [], {}
    for name in controller_order(summary):
        path = eval_dir / summary["files"][name]
        attrs = read_attrs(path)
        images = read_episode_images(path, tuple(dataset for dataset, _, _ in IMAGES.values()))
        for kind, (dataset, _, _) in IMAGES.items():
            # Every episode has the same number of retained frames: the mean of the episodes'
            # means is the mean over all retained frames (as summary.json's figures use it).
            image = images[dataset].mean(axis=0)
            hdu = fits.PrimaryHDU(image, fits_header(summary, attrs, name, kind, image.shape, changed))
            out = eval_dir / FITS_DIR / f"{name}_{kind}.fits"
            with atomic_path(out) as tmp:
                hdu.writeto(tmp)
            written.append(out)
    if changed:  # said, not silent: which values the headers hold otherwise
        shown = "; ".join(f"{k} {v!r} as {'undefined' if w is fits.card.UNDEFINED else repr(w)}"
                          for k, (v, w) in changed.items())
        print(f"po4ncpa: note: {eval_dir / FITS_DIR}: FITS headers hold printable ASCII and finite numbers only: "
              f"{shown}", file=sys.stderr)
    return written
