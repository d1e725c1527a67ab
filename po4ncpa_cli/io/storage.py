"""Episodes on disk: one self-describing HDF5 layout for training and evaluation.

Layout (schema version :data:`SCHEMA_VERSION`), readable with plain h5py (the full table, with
an example rebuilding an OPD from a file alone, is in docs/files.md)::

    /                       attrs: schema = "po4ncpa-episodes", schema_version, kind (training |
                                   evaluation), config_yaml (resolved config), seed, packages
                                   (JSON of versions), created (ISO time), time_axis (the
                                   convention below, in words), provenance (po4ncpa_version,
                                   git_commit, reference: the paper), orientation (of the pupil
                                   and detector axes, in words), and the system's scalars:
                                   offaxis_peak_photons (raw contrast = image / it),
                                   pixel_scale_lambda_d, lambda_over_d_mas, pixel_scale_mas,
                                   frame_time_s, wavelength_m, diameter_m; plus any caller attrs
    /system/                noll_indices (n_modes,) int, the Noll index of each mode (columns
                            of the *_coeffs datasets); separation_lambda_d (ny, nx) float64,
                            each pixel centre's distance to the optical axis; x_lambda_d (nx,),
                            y_lambda_d (ny,), x_mas, y_mas: detector pixel-centre coordinates;
                            modes (n_modes, N, N) float64, the orthonormal DM modes on the N x N
                            pupil grid (OPD in metres = coeffs @ modes); pupil, lyot_stop (N, N)
                            float64 amplitude transmissions; pupil_x_m (N,), pupil_y_m (N,)
    /episodes/<NNNNNN>/     one group per episode, NNNNNN = episode index (6 digits)
        attrs: episode (int), controller (str), seed (int)
        images       (T, ny, nx) float32  photons per pixel (as observed); chunked, gzip + shuffle
        dm_coeffs    (T, n_modes) float64 metres, the DM's shape during each frame
        actions      (T - 1, n_modes) float64 metres, the command computed from frame t, on the
                     DM (clipped) during frame t + 1: dm_coeffs[1:] (without a DM gain error)
        ncpa_coeffs  (T, n_modes) float64 metres, projection of each frame's NCPA
        strehl       (T,)         float64 exact Strehl of each frame
        reward       (T,)         float64 each frame's reward (-||o_t||^2, so reward[t + 1]
                                  is what actions[t] earned)
        residual_rms (T,)         float64 metres (whole residual, piston removed)
        evaluation files (po4ncpa evaluate; root attrs also controller, protocol JSON) add:
        time (T,) s, and noise-free images (ny, nx) float64 photons: mean_psf /
        mean_image_noiseless (non-coronagraphic PSF / science image, means over the retained
        frames t >= protocol discard), final_psf / final_image_noiseless (frame T - 1)
    Every dataset of the layout has a ``units`` attribute (as in version 1: "1" dimensionless,
    "photons per pixel", "lambda/D"; the table :data:`DATASETS` holds every dataset's),
    ``units_astropy`` (the same unit as ``astropy.units.Unit`` parses it: "ph / pix", "" for
    dimensionless, one lambda/D as the angle it is, e.g. "57.73 mas") and a ``description``. Axes
    carry HDF5 dimension labels (frame, mode, y, x, pupil_y, pupil_x) and the dimension scales of
    /system (and, in evaluation files, each episode's ``time``) attached to them.

Schema history: version 1 had no /system modes, pupil, Lyot stop or coordinates, no
``units_astropy``, ``description``, dimension scales or compression; :func:`read_episodes`
reads both.

Time axis (training and evaluation alike): frames t = 0 .. T - 1; frame 0 is taken right after
the reset with the DM flat; the command computed from frame t acts on frame t + 1 (one-frame
delay). A training episode of ``sim.episode_steps = S`` commands has T = S + 1 frames; an
evaluation episode of ``eval.<mode>.steps = T`` frames has T - 1 commands.

Files are built in memory and written atomically (:mod:`.files`); a received file is opened
only if it is a regular one, and checked before it is read: self-contained (no external or soft
link, virtual dataset or external storage) and no dataset larger than its layout allows.
"""

from __future__ import annotations

import io
import json
import math
import os
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Mapping, NamedTuple, Optional, Sequence

import h5py
import numpy as np

from ..errors import first_line
from .files import StorageError, open_regular, write_bytes_atomic
from .provenance import PAPER_REFERENCE, git_commit, software_version

SCHEMA = "po4ncpa-episodes"
SCHEMA_VERSION = 2
#: The schema versions :func:`read_episodes` reads (version 1: no /system modes, pupil, Lyot
#: stop or coordinates, no units_astropy, description, dimension scales or compression).
READABLE_VERSIONS = (1, 2)
#: HDF5 file-format bounds: the 1.8 format (readable by any HDF5 since 2008), which stores large
#: attributes densely (the dimension scales' back-references grow with the number of episodes).
LIBVER = ("v108", "v108")
#: Milliarcseconds per radian (separations on sky).
MAS_PER_RAD = 180 / np.pi * 3.6e6
REQUIRED_DATASETS = ("images", "dm_coeffs", "ncpa_coeffs", "strehl", "reward")
#: A received file's datasets (every episode's and /system's, as the readers read them) may
#: declare at most this many bytes more than ``MAX_INFLATION`` times the file's size: a file
#: written by :func:`write_episodes` declares at most about 40 times its size (identical
#: noise-free frames: images gzip + shuffle 40:1; noisy frames 1.3:1), a compression bomb
#: (gzip inflates up to 1032:1) or a dataset without stored data (read as its fill value) more.
MAX_INFLATION = 100
INFLATION_ALLOWANCE = 64 << 20


class DatasetSpec(NamedTuple):
    """One dataset of the layout: ``units`` (this layout's form, "1" dimensionless), ``dims`` its
    HDF5 dimension labels (one per axis), ``description`` its ``description`` attribute."""
    units: str
    dims: tuple[str, ...]
    description: str


#: ``units`` in the form ``astropy.units.Unit`` parses ("lambda/D" is written per file as the
#: angle one lambda/D is, in mas: :func:`astropy_units`).
ASTROPY_UNITS = {"photons per pixel": "ph / pix", "1": "", "m": "m", "s": "s", "mas": "mas", "": ""}
#: Every dataset of the layout: its ``units`` attribute ("1": dimensionless; as in schema version 1),
#: its HDF5 dimension labels (one per axis) and its ``description`` attribute.
DATASETS: dict[str, DatasetSpec] = {
    "images": DatasetSpec("photons per pixel", ("frame", "y", "x"),
                        "observed frames: photons per pixel per frame; the known mean background subtracted when "
                        "the config_yaml's camera.subtract_background is true (the default), its shot noise kept"),
    "dm_coeffs": DatasetSpec("m", ("frame", "mode"),
                        "the DM's shape during each frame, metres of RMS OPD per orthonormal mode "
                        "(/system/modes); the commands times the DM gains (the commands themselves without a gain "
                        "error)"),
    "actions": DatasetSpec("m", ("frame", "mode"),
                        "the command computed from frame t, on the DM (clipped) during frame t + 1, metres per "
                        "mode"),
    "ncpa_coeffs": DatasetSpec("m", ("frame", "mode"),
                        "weighted least-squares projection of each frame's NCPA (plus the low-wind effect, if on) "
                        "on /system/modes, metres per mode"),
    "strehl": DatasetSpec("1", ("frame",),
                        "exact Strehl of each frame's whole residual phase, |sum A exp(i phi)|^2 / |sum A|^2"),
    "reward": DatasetSpec("1", ("frame",),
                        "each frame's reward; reward[t + 1] is what actions[t] earned"),
    "residual_rms": DatasetSpec("m", ("frame",),
                        "RMS OPD of each frame's whole residual (NCPA - DM, fitting error included, piston "
                        "removed)"),
    "time": DatasetSpec("s", ("frame",),
                        "time of each frame since the reset"),
    "mean_psf": DatasetSpec("photons per pixel", ("y", "x"),
                        "noise-free non-coronagraphic PSF, mean over the retained frames (t >= protocol discard)"),
    "mean_image_noiseless": DatasetSpec("photons per pixel", ("y", "x"),
                        "noise-free coronagraphic science image without background, mean over the retained frames "
                        "(t >= protocol discard)"),
    "final_psf": DatasetSpec("photons per pixel", ("y", "x"),
                        "noise-free non-coronagraphic PSF of the last frame"),
    "final_image_noiseless": DatasetSpec("photons per pixel", ("y", "x"),
                        "noise-free coronagraphic science image of the last frame, without background"),
    "noll_indices": DatasetSpec("1", ("mode",),
                        "Noll index of each mode: the mode axis of the *_coeffs datasets and of modes"),
    "separation_lambda_d": DatasetSpec("lambda/D", ("y", "x"),
                        "distance of each detector pixel centre to the optical axis"),
    "x_lambda_d": DatasetSpec("lambda/D", ("x",),
                        "detector pixel-centre x coordinate (columns of the images), from the optical axis"),
    "y_lambda_d": DatasetSpec("lambda/D", ("y",),
                        "detector pixel-centre y coordinate (rows of the images), from the optical axis"),
    "x_mas": DatasetSpec("mas", ("x",),
                        "detector pixel-centre x coordinate on sky, from the optical axis"),
    "y_mas": DatasetSpec("mas", ("y",),
                        "detector pixel-centre y coordinate on sky, from the optical axis"),
    "modes": DatasetSpec("1", ("mode", "pupil_y", "pupil_x"),
                        "orthonormal DM modes on the pupil grid (zero where the pupil transmits nothing): the OPD "
                        "in metres of coefficients c (n_modes,) in metres is c @ modes.reshape(n_modes, -1); "
                        "orthonormal under the weights pupil / pupil.sum()"),
    "pupil": DatasetSpec("1", ("pupil_y", "pupil_x"),
                        "pupil amplitude transmission (grey edges, spiders): the weights of the modal projection"),
    "lyot_stop": DatasetSpec("1", ("pupil_y", "pupil_x"),
                        "Lyot stop amplitude transmission"),
    "pupil_x_m": DatasetSpec("m", ("pupil_x",),
                        "pupil-grid pixel-centre x coordinate (columns of modes, pupil, lyot_stop)"),
    "pupil_y_m": DatasetSpec("m", ("pupil_y",),
                        "pupil-grid pixel-centre y coordinate (rows of modes, pupil, lyot_stop)"),
}
#: The /system datasets that are dimension scales, for each label (an evaluation episode's
#: ``time`` is the scale of its own frame axis).
SCALES = {"mode": ("noll_indices",), "x": ("x_lambda_d", "x_mas"), "y": ("y_lambda_d", "y_mas"),
          "pupil_x": ("pupil_x_m",), "pupil_y": ("pupil_y_m",)}
#: Datasets of at least this many elements and two axes are chunked and compressed (gzip + shuffle).
COMPRESS_MIN_SIZE = 1024
#: Elements per chunk at most (about 256 KiB of float32 frames): whole frames or modes per chunk.
CHUNK_ELEMENTS = 65536
TIME_AXIS = ("frames t = 0 .. T-1; frame 0 taken right after the reset with the DM flat; the command computed from "
             "frame t (actions[t]) is on the DM during frame t+1 (dm_coeffs[t+1]); reward[t] is frame t's")
ORIENTATION = ("pupil arrays are [iy, ix] at (pupil_y_m[iy], pupil_x_m[ix]); detector images are [iy, ix] at "
               "(y_lambda_d[iy], x_lambda_d[ix]), row 0 the most negative y (draw with origin='lower', as the reports "
               "and DS9 show FITS). The detector axes are the pupil's (HCIPy Fraunhofer propagation, no inversion): "
               "an OPD rising by one wavelength across D along +x moves the PSF by +1 lambda/D in x. No sky "
               "orientation (north, east, position angle) is simulated.")


def astropy_units(units: str, lambda_over_d_mas: Optional[float] = None) -> str:
    """``units`` (this layout's form) as ``astropy.units.Unit`` parses it: "lambda/D" becomes the
    angle of one lambda/D in mas (``"57.73... mas"``), which the file's ``lambda_over_d_mas`` gives."""
    if units == "lambda/D":
        if lambda_over_d_mas is None:
            raise ValueError("a dataset in lambda/D needs the file's lambda_over_d_mas attribute (run_metadata)")
        return f"{float(lambda_over_d_mas)!r} mas"
    return ASTROPY_UNITS[units]


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine results."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"po4ncpa": software_version()}
    for name in ("hcipy", "numpy", "scipy", "torch", "hydra-core", "omegaconf", "h5py", "gymnasium"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


def episode_file_metadata(optics) -> dict[str, Any]:
    """What an episode file records of the system (root attrs of the layout, and its ``/system``
    arrays under the key ``"system"``), from an :class:`~po4ncpa_cli.optics.system.OpticalSystem`."""
    lambda_d_mas = float(optics.lambda_over_d_rad * MAS_PER_RAD)
    pixel = 1.0 / float(optics.camera.pixels_per_lambda_d)
    ny, nx = optics.image_shape
    focal = optics.focal_grid
    separation = np.asarray(focal.as_("polar").r).reshape(optics.image_shape) / optics.lambda_over_d_rad
    x = np.asarray(focal.x).reshape(ny, nx)[0] / optics.lambda_over_d_rad        # (nx,) lambda/D
    y = np.asarray(focal.y).reshape(ny, nx)[:, 0] / optics.lambda_over_d_rad     # (ny,) lambda/D
    n = int(optics.telescope.pupil_pixels)
    pupil = np.asarray(optics.aperture, dtype=np.float64)
    modes = np.where(pupil > 0, optics.modes, 0.0).reshape(optics.n_modes, n, n)
    grid = optics.pupil_grid
    return {
        "offaxis_peak_photons": float(optics.offaxis_peak_photons),
        "pixel_scale_lambda_d": pixel,
        "lambda_over_d_mas": lambda_d_mas,
        "pixel_scale_mas": pixel * lambda_d_mas,
        "frame_time_s": 1.0 / float(optics.camera.frame_rate_hz),
        "wavelength_m": float(optics.telescope.wavelength_m),
        "diameter_m": float(optics.telescope.diameter_m),
        "orientation": ORIENTATION,
        "system": {"noll_indices": np.asarray(optics.noll_indices, dtype=np.int64),
                   "separation_lambda_d": separation.astype(np.float64),
                   "x_lambda_d": x, "y_lambda_d": y, "x_mas": x * lambda_d_mas, "y_mas": y * lambda_d_mas,
                   "modes": modes, "pupil": pupil.reshape(n, n),
                   "lyot_stop": np.asarray(optics.lyot_stop, dtype=np.float64).reshape(n, n),
                   "pupil_x_m": np.asarray(grid.x).reshape(n, n)[0],
                   "pupil_y_m": np.asarray(grid.y).reshape(n, n)[:, 0]},
    }


def write_episodes(path: Path | str, episodes: Sequence[Mapping[str, Any]], attrs: Mapping[str, Any]) -> Path:
    """Write ``episodes`` atomically to ``path``.

    Each episode maps datasets of the layout (``REQUIRED_DATASETS`` and others of :data:`DATASETS`) to
    arrays with a leading time axis, plus the scalars ``episode`` (int), ``controller`` (str) and
    ``seed`` (int); ``actions`` is added from ``dm_coeffs``. ``attrs`` must hold ``config_yaml``
    and ``seed``; its ``system`` entry (a dict of arrays, :func:`episode_file_metadata`) becomes
    the ``/system`` group. Package versions, provenance, schema, time-axis convention and
    creation time are added here, and each dataset's ``units``, ``units_astropy`` and
    ``description``, its dimension labels and scales.
    """
    path = Path(path)
    # The file is built in memory and written with plain file I/O: HDF5 never touches the disk,
    # so a full disk is one OSError (ENOSPC) that the atomic writer cleans up after. HDF5
    # writing to a file that fills up prints pages of errors and can crash the process.
    image = io.BytesIO()
    lambda_d_mas = attrs.get("lambda_over_d_mas")
    with h5py.File(image, "w", libver=LIBVER) as f:
        f.attrs["schema"] = SCHEMA
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["packages"] = json.dumps(package_versions())
        f.attrs["po4ncpa_version"] = software_version()
        f.attrs["git_commit"] = git_commit()
        f.attrs["reference"] = PAPER_REFERENCE
        f.attrs["created"] = datetime.now(timezone.utc).isoformat()
        f.attrs["time_axis"] = TIME_AXIS
        for key, value in attrs.items():
            if key == "system":
                for name, array in value.items():
                    _dataset(f.require_group("system"), name, array, lambda_d_mas)
            else:
                f.attrs[key] = value
        group = f.create_group("episodes")
        for ep in episodes:
            g = group.create_group(f"{int(ep['episode']):06d}")
            for key in ("episode", "controller", "seed"):
                g.attrs[key] = ep[key]
            for key, value in ep.items():
                if key not in ("episode", "controller", "seed"):
                    _dataset(g, key, value, lambda_d_mas)
            if "dm_coeffs" in ep and "actions" not in ep:
                _dataset(g, "actions", np.asarray(ep["dm_coeffs"])[1:], lambda_d_mas)
        # Scales are attached once every dataset exists: each attachment rewrites the scale's
        # list of back-references, and interleaved with the datasets' creation the freed copies
        # are not reused (measured: 500 episodes of three (4, 6) datasets, 1.4 MB attached at
        # the end, 18.7 MB attached as they were created).
        _attach_scales(f)
    return write_bytes_atomic(path, image.getbuffer())


def _dataset(group, name: str, value, lambda_over_d_mas: Optional[float] = None) -> None:
    """One dataset of the layout with its attributes and dimension labels; chunked and
    compressed (gzip + shuffle, lossless) when it has two axes or more and ``COMPRESS_MIN_SIZE``
    elements: whole frames (or modes) per chunk, about ``CHUNK_ELEMENTS`` elements each."""
    array = np.asarray(value)
    options: dict[str, Any] = {}
    if array.ndim >= 2 and array.size >= COMPRESS_MIN_SIZE and (np.issubdtype(array.dtype, np.number)
                                                                or array.dtype == bool):
        per_row = int(np.prod(array.shape[1:]))
        rows = max(1, min(array.shape[0], CHUNK_ELEMENTS // max(per_row, 1)))
        options = {"chunks": (rows, *array.shape[1:]), "compression": "gzip", "compression_opts": 4, "shuffle": True}
    if name not in DATASETS:
        raise ValueError(f"dataset {name!r} is not in the episode layout (io/storage.DATASETS): "
                         "give it units, dimension labels and a description there")
    spec = DATASETS[name]
    if len(spec.dims) != array.ndim:
        raise ValueError(f"dataset {name!r} has {array.ndim} axes, the layout's {len(spec.dims)}: "
                         f"{', '.join(spec.dims)}")
    ds = group.create_dataset(name, data=array, **options)
    units = spec.units
    ds.attrs["units"] = units
    ds.attrs["units_astropy"] = astropy_units(units, lambda_over_d_mas)
    ds.attrs["description"] = spec.description
    for axis, label in enumerate(spec.dims):
        ds.dims[axis].label = label


def _attach_scales(f) -> None:
    """Make the /system coordinates dimension scales and attach them to every axis of the file
    whose label they stand for (and of the same length); in each episode holding ``time``,
    attach it to the frame axis of that episode's per-frame datasets."""
    system = f.get("system")
    scales: dict[str, list] = {}
    for label, names in SCALES.items():
        for name in names:
            ds = system.get(name) if isinstance(system, h5py.Group) else None
            if isinstance(ds, h5py.Dataset) and ds.ndim == 1:
                ds.make_scale(name)
                scales.setdefault(label, []).append(ds)
    groups = [system] if isinstance(system, h5py.Group) else []
    groups += [g for g in f["episodes"].values()]
    for g in groups:
        time_scale = g.get("time") if g.name != "/system" else None
        if isinstance(time_scale, h5py.Dataset) and time_scale.ndim == 1:
            time_scale.make_scale("time")
        else:
            time_scale = None
        for name, ds in g.items():
            if not isinstance(ds, h5py.Dataset) or ds.is_scale:
                continue
            for axis in range(ds.ndim):
                label = ds.dims[axis].label
                found = [time_scale] if label == "frame" and time_scale is not None else scales.get(label, [])
                for scale in found:
                    if scale.shape[0] == ds.shape[axis]:
                        ds.dims[axis].attach_scale(scale)


def _plain(attrs) -> dict[str, Any]:
    """HDF5 attributes as Python values: scalars via ``.item()``, arrays as they are."""
    return {k: (v.item() if np.ndim(v) == 0 and hasattr(v, "item") else v) for k, v in attrs.items()}


@contextmanager
def _open_received(path: Path) -> Iterator[tuple[h5py.File, int]]:
    """``(file, its size in bytes)``: ``path`` opened read-only with h5py through :func:`open_regular`
    (a FIFO is refused, not waited on; h5py reads the descriptor checked), after
    :func:`_refuse_outside` checked that nothing in it leads out of the file."""
    with open_regular(path, "rb") as fh, h5py.File(fh, "r") as f:
        size = os.fstat(fh.fileno()).st_size
        _refuse_outside(path, f, size)
        yield f, size


def _refuse_outside(path: Path, f: h5py.File, size: int) -> None:
    """One-line :class:`StorageError` unless the open file ``f`` (``size`` bytes) is self-contained:
    every link is a hard link (no external link to another file, no soft link: the layout has
    none), no dataset is virtual (VDS: data of other files) or keeps its data in external raw
    files, and no attribute of a group (read as the file's and the episodes' metadata) declares
    more bytes than the file holds. Walks the links without following any (H5Lvisit) and reads
    no data."""
    problem = _attrs_problem("/", f.id, size) or f.id.links.visit(
        lambda name, info: _link_problem(f, name, info.type, size), info=True)
    if problem:
        raise StorageError(f"{path}: {problem}")


def _link_problem(f: h5py.File, name: bytes, kind: int, size: int) -> Optional[str]:
    """Why the link ``name`` of ``f`` (of H5L type ``kind``), or the object it leads to, leads out of
    the file; ``None`` if it does not (a visit callback: an exception raised in one does not come
    through h5py, a value stops the visit)."""
    where = "/" + name.decode(errors="replace")
    if kind == h5py.h5l.TYPE_EXTERNAL:
        filename, inner = (v.decode(errors="replace") for v in f.id.links.get_val(name))
        return (f"{where} is an external link to {filename}:{inner}; a received episode file must be "
                "self-contained, po4ncpa follows no link out of it")
    if kind == h5py.h5l.TYPE_SOFT:
        return (f"{where} is a soft link to {f.id.links.get_val(name).decode(errors='replace')}; the episode layout "
                "has no links (a received file must be self-contained)")
    if kind != h5py.h5l.TYPE_HARD:
        return f"{where} is a link of another kind (type {kind}); the episode layout has only groups and datasets"
    oid = h5py.h5o.open(f.id, name)
    if isinstance(oid, h5py.h5d.DatasetID):
        dcpl = oid.get_create_plist()
        if dcpl.get_layout() == h5py.h5d.VIRTUAL:
            return (f"dataset {where} is virtual (its data are in other files); a received episode file must hold "
                    "its own data")
        if dcpl.get_external_count():
            return (f"dataset {where} keeps its data in external files "
                    f"({dcpl.get_external(0)[0].decode(errors='replace')}, ...); a received episode file must hold "
                    "its own data")
        return None
    return _attrs_problem(where, oid, size) if isinstance(oid, h5py.h5g.GroupID) else None


def _attrs_problem(where: str, oid, size: int) -> Optional[str]:
    """An attribute's data are stored whole in the file: one declaring more than ``size`` bytes is refused."""
    for index in range(h5py.h5o.get_info(oid).num_attrs):
        aid = h5py.h5a.open(oid, index=index)
        declared = math.prod(aid.shape or ()) * aid.dtype.itemsize
        if declared > size:
            return (f"attribute {aid.name.decode(errors='replace')} of {where} declares shape {aid.shape} "
                    f"{aid.dtype} ({declared} bytes), more than the file's {size} bytes")
    return None


def _datasets_read(f: h5py.File) -> list[tuple[str, h5py.h5d.DatasetID]]:
    """``(path, dataset)`` of every dataset the readers read: each episode group's own datasets
    (``/episodes/<NNNNNN>/<name>``, once per link) and every dataset under ``/system``. Low-level
    identifiers (their ``shape`` and ``dtype``), opened through the hard links :func:`_refuse_outside` left."""
    found: list[tuple[str, h5py.h5d.DatasetID]] = []

    def datasets_of(gid, where: str, recurse: bool) -> None:
        for name in sorted(gid):
            oid = h5py.h5o.open(gid, name)
            inner = f"{where}/{name.decode(errors='replace')}"
            if isinstance(oid, h5py.h5d.DatasetID):
                found.append((inner, oid))
            elif isinstance(oid, h5py.h5g.GroupID) and recurse and inner.count("/") < 64:
                datasets_of(oid, inner, where != "/episodes")

    for top in ("episodes", "system"):
        if top in f and f.get(top, getclass=True) is h5py.Group:
            datasets_of(h5py.h5o.open(f.id, top.encode()), f"/{top}", True)
    return found


def _check_contents(path: Path, f: h5py.File, size: int) -> None:
    """One-line :class:`StorageError` unless every dataset the readers read (:func:`_datasets_read`)
    declares, before any of it is read: fixed-size elements (no variable-length data, strings or
    references: the layout has none); in all at most ``INFLATION_ALLOWANCE + MAX_INFLATION * size``
    bytes (memory stays bounded by the file's content: a compression bomb, or a dataset declared
    without data, is refused); and, for the datasets of the layout, the writer's dtypes and the
    shapes the file's own layout gives them (:func:`_layout_problem`)."""
    found = _datasets_read(f)
    for where, ds in found:
        if ds.dtype.hasobject:
            raise StorageError(f"{path}: dataset {where} holds variable-length data ({ds.dtype}), which the episode "
                               "layout never has")
    declared = {where: math.prod(ds.shape or ()) * ds.dtype.itemsize for where, ds in found}
    allowed = INFLATION_ALLOWANCE + MAX_INFLATION * size
    if sum(declared.values()) > allowed:
        where, ds = max(found, key=lambda item: declared[item[0]])
        raise StorageError(f"{path}: its datasets declare {sum(declared.values())} bytes (the largest: {where}, shape "
                           f"{ds.shape} {ds.dtype}), more than a {size}-byte episode file holds (at most "
                           f"{allowed} bytes: {MAX_INFLATION} times its size plus {INFLATION_ALLOWANCE >> 20} MiB)")
    dims: dict[str, tuple[int, str]] = {}
    current = None
    episodes = sorted((item for item in found if item[0].startswith("/episodes/")), key=lambda i: _layout_order(i[0]))
    for where, ds in episodes + [item for item in found if item[0].startswith("/system/")]:
        parent, name = where.rsplit("/", 1)
        if parent != current:
            current = parent
            dims.pop("frame", None)  # each episode has its own number of frames
        if name in DATASETS and parent.count("/") in (1, 2):  # /system/<name>, /episodes/<NNNNNN>/<name>
            problem = _layout_problem(name, where, ds, dims)
            if problem:
                raise StorageError(f"{path}: dataset {where} has {problem}")


def _layout_order(where: str) -> tuple[str, int]:
    """Episode datasets by episode, each episode's ``images`` (which give its frames) first."""
    group, name = where.rsplit("/", 1)
    return group, (list(DATASETS).index(name) if name in DATASETS else len(DATASETS))


def _layout_problem(name: str, where: str, ds: h5py.h5d.DatasetID,
                    dims: dict[str, tuple[int, str]]) -> Optional[str]:
    """How dataset ``name`` of the layout (at ``where``) departs from the writer's dtype (integers
    for ``noll_indices``, float32 or float64 otherwise) or from the shape ``dims`` (axis label ->
    (length, the dataset it was taken from), from the datasets checked before; unknown lengths are
    taken from this one) gives it; ``actions`` has one frame fewer. ``None`` if it does not, or if
    it is empty (nothing is read: the callers name an empty dataset in their own words)."""
    spec, dtype = DATASETS[name], ds.dtype
    if name == "noll_indices":
        if dtype.kind not in "iu" or dtype.itemsize > 8:
            return f"dtype {dtype}, the layout's integers (int64)"
    elif dtype.kind != "f" or dtype.itemsize not in (4, 8):
        return f"dtype {dtype}, the layout's float32 or float64"
    if math.prod(ds.shape) == 0:
        return None
    if len(ds.shape) != len(spec.dims):
        return f"shape {ds.shape}, the layout's {len(spec.dims)} axes ({', '.join(spec.dims)})"
    offset = {"frame": -1} if name == "actions" else {}
    expected = []
    for label, n in zip(spec.dims, ds.shape):
        if label not in dims:
            dims[label] = (n - offset.get(label, 0), where)
        expected.append(dims[label][0] + offset.get(label, 0))
    if tuple(expected) != ds.shape:
        sources = ", ".join(dict.fromkeys(dims[label][1] for label in spec.dims))
        return (f"shape {ds.shape}, the file's layout gives it {tuple(expected)} ({', '.join(spec.dims)}; lengths "
                f"from {sources})")
    return None


def read_attrs(path: Path | str) -> dict[str, Any]:
    """The root attributes of an episode file (scalars as Python values); :class:`StorageError` if
    unreadable, not a regular file, or not self-contained (:func:`_refuse_outside`)."""
    try:
        with _open_received(Path(path)) as (f, _):
            return _plain(f.attrs)
    except StorageError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise StorageError(f"{path}: unreadable or corrupt HDF5 file ({first_line(exc)})") from None


def read_episodes(path: Path | str,
                  datasets: Optional[Sequence[str]] = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Read a file written by :func:`write_episodes`: ``(episodes, root attrs)``.

    ``datasets``: read only these datasets of each episode (which must all hold them), e.g. the
    per-episode images without the frames; ``None``: every dataset. The layout is checked either
    way. Raises :class:`StorageError` (one line) for a missing, corrupt, truncated or foreign file,
    including one whose groups, datasets or time axes do not follow the layout, one that is not a
    regular file (a FIFO is refused, not waited on), one with links, virtual or external data
    leading out of it (:func:`_refuse_outside`), and one whose datasets declare dtypes or shapes
    the layout does not give them or more bytes than the file can hold (:func:`_check_contents`),
    before any data is read. Only arrays and attributes are read: nothing in the file is ever
    executed or unpickled.
    """
    path = Path(path)
    if not os.path.exists(path):
        raise StorageError(f"{path}: no such episode file")
    try:
        with _open_received(path) as (f, size):
            attrs, groups = _episode_groups(path, f, datasets)
            _check_contents(path, f, size)
            episodes = []
            for g in groups:
                ep = {k: g[k][()] for k in g.keys() if isinstance(g.get(k), h5py.Dataset)
                      and (datasets is None or k in datasets)}
                ep.update(_plain(g.attrs))
                episodes.append(ep)
    except StorageError:
        raise
    except (OSError, KeyError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
        raise StorageError(f"{path}: unreadable or corrupt HDF5 file ({first_line(exc)})") from None
    return episodes, attrs


def _episode_groups(path: Path, f: h5py.File, datasets: Optional[Sequence[str]]) -> tuple[dict[str, Any], list]:
    """``(root attrs, episode groups in order)`` of an open episode file whose schema, version,
    groups, datasets (:data:`REQUIRED_DATASETS` and ``datasets``) and time axes follow the
    layout; one-line :class:`StorageError` otherwise. Reads attributes and shapes, no data."""
    schema = f.attrs.get("schema")
    if not isinstance(schema, str) or schema != SCHEMA:
        raise StorageError(f"{path}: not a po4ncpa episode file (schema attribute {schema!r})")
    version = int(f.attrs.get("schema_version", -1))
    if version not in READABLE_VERSIONS:
        raise StorageError(f"{path}: schema version {version}, this po4ncpa reads versions "
                           f"{', '.join(map(str, READABLE_VERSIONS[:-1]))} and {READABLE_VERSIONS[-1]}")
    attrs = _plain(f.attrs)
    group = f.get("episodes")
    if not isinstance(group, h5py.Group):
        raise StorageError(f"{path}: not a po4ncpa episode file (no /episodes group)")
    groups = []
    for name in sorted(group.keys()):
        g = group[name]
        if not isinstance(g, h5py.Group):
            raise StorageError(f"{path}: /episodes/{name} is not an episode group")
        wanted = list(REQUIRED_DATASETS) + [k for k in (datasets or ()) if k not in REQUIRED_DATASETS]
        missing = [k for k in wanted if not isinstance(g.get(k), h5py.Dataset)]
        if missing:
            raise StorageError(f"{path}: episode {name} lacks datasets {', '.join(missing)}")
        lengths = {k: (g[k].shape[0] if g[k].ndim else None) for k in REQUIRED_DATASETS}
        if len(set(lengths.values())) != 1 or None in lengths.values():
            raise StorageError(f"{path}: episode {name} has inconsistent time axes "
                               f"({', '.join(f'{k}: {n}' for k, n in lengths.items())})")
        groups.append(g)
    return attrs, groups


def read_system(path: Path | str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``(system, units)`` of an episode file: the datasets under ``/system`` (by their path
    inside it, e.g. ``noll_indices``), and the ``units`` attribute of each of them and of each
    dataset of the first episode (by name), as the file records them. Call it on a file
    :func:`read_episodes` accepted; :class:`StorageError` (one line) if it cannot be read, or if
    its datasets fail :func:`_refuse_outside` or :func:`_check_contents` (checked before any is read)."""
    system: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}

    def units_of(dataset) -> str:
        value = dataset.attrs.get("units", "")
        return value.decode() if isinstance(value, bytes) else str(value)

    path = Path(path)
    try:
        with _open_received(path) as (f, size):
            _check_contents(path, f, size)
            group = f.get("system")
            if isinstance(group, h5py.Group):
                def visit(name, obj):
                    if isinstance(obj, h5py.Dataset):
                        system[name] = obj[()]
                        units[name] = units_of(obj)

                group.visititems(visit)
            episodes = f.get("episodes")
            first = sorted(episodes.keys())[0] if isinstance(episodes, h5py.Group) and len(episodes) else None
            if first is not None:
                for name, obj in episodes[first].items():
                    if isinstance(obj, h5py.Dataset):
                        units[name] = units_of(obj)
    except StorageError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise StorageError(f"{path}: unreadable or corrupt HDF5 file ({first_line(exc)})") from None
    return system, units


def run_metadata(cfg, optics) -> dict[str, Any]:
    """Root attributes every episode file of a run carries: resolved config YAML, seed, and the
    system's metadata (:func:`episode_file_metadata`)."""
    from ..config import to_yaml

    return {"config_yaml": to_yaml(cfg), "seed": int(cfg.seed), **episode_file_metadata(optics)}


