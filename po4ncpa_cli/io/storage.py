"""Episodes on disk: one self-describing HDF5 layout for training and evaluation.

Layout (schema version :data:`SCHEMA_VERSION`), readable with plain h5py::

    /                       attrs: schema = "po4ncpa-episodes", schema_version, kind (training |
                                   evaluation), config_yaml (resolved config), seed, packages
                                   (JSON of versions), created (ISO time), time_axis (the
                                   convention below, in words), and the system's scalars:
                                   offaxis_peak_photons (raw contrast = image / it),
                                   pixel_scale_lambda_d, lambda_over_d_mas, pixel_scale_mas,
                                   frame_time_s, wavelength_m, diameter_m; plus any caller attrs
    /system/                datasets: noll_indices (n_modes,) int, the Noll index of each mode
                            (columns of the *_coeffs datasets); separation_lambda_d (ny, nx)
                            float64, each pixel centre's distance to the optical axis
    /episodes/<NNNNNN>/     one group per episode, NNNNNN = episode index (6 digits)
        attrs: episode (int), controller (str), seed (int)
        images       (T, ny, nx) float32  photons per pixel (as observed)
        dm_coeffs    (T, n_modes) float64 metres, DM command on the DM during each frame
        actions      (T - 1, n_modes) float64 metres, the command computed from frame t, on the
                     DM (clipped) during frame t + 1: dm_coeffs[1:]
        ncpa_coeffs  (T, n_modes) float64 metres, projection of each frame's NCPA
        strehl       (T,)         float64 exact Strehl of each frame
        reward       (T,)         float64 each frame's reward (-||o_t||^2, so reward[t + 1]
                                  is what actions[t] earned)
        residual_rms (T,)         float64 metres (whole residual, piston removed)
        (optional extra (T, ...) datasets)
        evaluation files (po4ncpa evaluate; root attrs also controller, protocol JSON) add:
        time (T,) s, and noise-free images (ny, nx) float64 photons: mean_psf /
        mean_image_noiseless (non-coronagraphic PSF / science image, means over the retained
        frames t >= protocol discard), final_psf / final_image_noiseless (frame T - 1)
    Every dataset of the layout has a ``units`` attribute ("1": dimensionless; "" for a caller's
    extra dataset the layout does not know).

Time axis (training and evaluation alike): frames t = 0 .. T - 1; frame 0 is taken right after
the reset with the DM flat; the command computed from frame t acts on frame t + 1 (one-frame
delay). A training episode of ``sim.episode_steps = S`` commands has T = S + 1 frames; an
evaluation episode of ``eval.<mode>.steps = T`` frames has T - 1 commands.

Files are written atomically: built in memory, written to ``<name>.tmp-<pid>`` in the same
directory, flushed, fsynced, then renamed, so a file is either complete or absent. A write
failure (e.g. a full disk) leaves any earlier file of the same name untouched and no temporary
file behind.
"""

from __future__ import annotations

import io
import json
import os
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Mapping, Optional, Sequence

import h5py
import numpy as np

from ..errors import UserError, first_line

SCHEMA = "po4ncpa-episodes"
SCHEMA_VERSION = 1
#: Milliarcseconds per radian (separations on sky).
MAS_PER_RAD = 180 / np.pi * 3.6e6
REQUIRED_DATASETS = ("images", "dm_coeffs", "ncpa_coeffs", "strehl", "reward")
#: The ``units`` attribute of each dataset ("1": dimensionless).
UNITS = {"images": "photons per pixel", "dm_coeffs": "m", "actions": "m", "ncpa_coeffs": "m", "strehl": "1",
         "reward": "1", "residual_rms": "m", "time": "s", "mean_psf": "photons per pixel",
         "mean_image_noiseless": "photons per pixel", "final_psf": "photons per pixel",
         "final_image_noiseless": "photons per pixel", "noll_indices": "1", "separation_lambda_d": "lambda/D"}
TIME_AXIS = ("frames t = 0 .. T-1; frame 0 taken right after the reset with the DM flat; the command computed from "
             "frame t (actions[t]) is on the DM during frame t+1 (dm_coeffs[t+1]); reward[t] is frame t's")


class StorageError(UserError):
    """An episode file that is missing, truncated, corrupt or not ours (one-line message; the CLI
    prints it without traceback and exits with status 2)."""


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine results."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("po4ncpa", "hcipy", "numpy", "scipy", "torch", "hydra-core", "omegaconf", "h5py", "gymnasium"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "absent"
    return out


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success fsync and rename it onto ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was. An OS error
    (full disk, quota, read-only file system) comes out as one ``OSError`` naming ``path`` with
    the plain system message, whatever library wrote the file (h5py's are several lines long).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno:
            raise OSError(exc.errno, os.strerror(exc.errno), str(path)) from None
        raise


def _fsync_dir(folder: Path) -> None:
    """Make a rename durable (a crash of the machine, not only of the process, keeps it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory descriptors
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems that refuse it
        pass
    finally:
        os.close(fd)


def episode_file_metadata(optics) -> dict[str, Any]:
    """What an episode file records of the system (root attrs of the layout, and its ``/system``
    arrays under the key ``"system"``), from an :class:`~po4ncpa_cli.optics.system.OpticalSystem`."""
    lambda_d_mas = float(optics.lambda_over_d_rad * MAS_PER_RAD)
    pixel = 1.0 / float(optics.camera.pixels_per_lambda_d)
    separation = np.asarray(optics.focal_grid.as_("polar").r).reshape(optics.image_shape) / optics.lambda_over_d_rad
    return {
        "offaxis_peak_photons": float(optics.offaxis_peak_photons),
        "pixel_scale_lambda_d": pixel,
        "lambda_over_d_mas": lambda_d_mas,
        "pixel_scale_mas": pixel * lambda_d_mas,
        "frame_time_s": 1.0 / float(optics.camera.frame_rate_hz),
        "wavelength_m": float(optics.telescope.wavelength_m),
        "diameter_m": float(optics.telescope.diameter_m),
        "system": {"noll_indices": np.asarray(optics.noll_indices, dtype=np.int64),
                   "separation_lambda_d": separation.astype(np.float64)},
    }


def write_episodes(path: Path | str, episodes: Sequence[Mapping[str, Any]], attrs: Mapping[str, Any]) -> Path:
    """Write ``episodes`` atomically to ``path``.

    Each episode maps the datasets of the layout (``REQUIRED_DATASETS`` and optional extras) to
    arrays with a leading time axis, plus the scalars ``episode`` (int), ``controller`` (str) and
    ``seed`` (int); ``actions`` is added from ``dm_coeffs``. ``attrs`` must hold ``config_yaml``
    and ``seed``; its ``system`` entry (a dict of arrays, :func:`episode_file_metadata`) becomes
    the ``/system`` group. Package versions, schema, time-axis convention and creation time are
    added here, and each dataset's ``units``.
    """
    path = Path(path)
    # The file is built in memory and written with plain file I/O: HDF5 never touches the disk,
    # so a full disk is one OSError (ENOSPC) that the atomic writer cleans up after. HDF5
    # writing to a file that fills up prints pages of errors and can crash the process.
    image = io.BytesIO()
    with h5py.File(image, "w") as f:
        f.attrs["schema"] = SCHEMA
        f.attrs["schema_version"] = SCHEMA_VERSION
        f.attrs["packages"] = json.dumps(package_versions())
        f.attrs["created"] = datetime.now(timezone.utc).isoformat()
        f.attrs["time_axis"] = TIME_AXIS
        for key, value in attrs.items():
            if key == "system":
                for name, array in value.items():
                    _dataset(f.require_group("system"), name, array)
            else:
                f.attrs[key] = value
        group = f.create_group("episodes")
        for ep in episodes:
            g = group.create_group(f"{int(ep['episode']):06d}")
            for key in ("episode", "controller", "seed"):
                g.attrs[key] = ep[key]
            for key, value in ep.items():
                if key not in ("episode", "controller", "seed"):
                    _dataset(g, key, value)
            if "dm_coeffs" in ep and "actions" not in ep:
                _dataset(g, "actions", np.asarray(ep["dm_coeffs"])[1:])
    return write_bytes_atomic(path, image.getbuffer())


def _dataset(group, name: str, value) -> None:
    group.create_dataset(name, data=np.asarray(value)).attrs["units"] = UNITS.get(name, "")


def _plain(attrs) -> dict[str, Any]:
    """HDF5 attributes as Python values: scalars via ``.item()``, arrays as they are."""
    return {k: (v.item() if np.ndim(v) == 0 and hasattr(v, "item") else v) for k, v in attrs.items()}


def read_attrs(path: Path | str) -> dict[str, Any]:
    """The root attributes of an episode file (scalars as Python values); :class:`StorageError` if unreadable."""
    try:
        with h5py.File(path, "r") as f:
            return _plain(f.attrs)
    except (OSError, KeyError, ValueError) as exc:
        raise StorageError(f"{path}: unreadable or corrupt HDF5 file ({first_line(exc)})") from None


def read_episodes(path: Path | str,
                  datasets: Optional[Sequence[str]] = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Read a file written by :func:`write_episodes`: ``(episodes, root attrs)``.

    ``datasets``: read only these datasets of each episode (which must all hold them), e.g. the
    per-episode images without the frames; ``None``: every dataset. The layout is checked either
    way. Raises :class:`StorageError` (one line) for a missing, corrupt, truncated or foreign file,
    including one whose groups, datasets or time axes do not follow the layout. Only arrays and
    attributes are read: nothing in the file is ever executed or unpickled.
    """
    path = Path(path)
    if not path.is_file():
        raise StorageError(f"{path}: no such episode file")
    try:
        with h5py.File(path, "r") as f:
            schema = f.attrs.get("schema")
            if not isinstance(schema, str) or schema != SCHEMA:
                raise StorageError(f"{path}: not a po4ncpa episode file (schema attribute {schema!r})")
            version = int(f.attrs.get("schema_version", -1))
            if version != SCHEMA_VERSION:
                raise StorageError(f"{path}: schema version {version}, this po4ncpa reads {SCHEMA_VERSION}")
            attrs = _plain(f.attrs)
            group = f.get("episodes")
            if not isinstance(group, h5py.Group):
                raise StorageError(f"{path}: not a po4ncpa episode file (no /episodes group)")
            episodes = []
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
                ep = {k: g[k][()] for k in g.keys() if isinstance(g.get(k), h5py.Dataset)
                      and (datasets is None or k in datasets)}
                ep.update(_plain(g.attrs))
                episodes.append(ep)
    except StorageError:
        raise
    except (OSError, KeyError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
        raise StorageError(f"{path}: unreadable or corrupt HDF5 file ({first_line(exc)})") from None
    return episodes, attrs


def read_system(path: Path | str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``(system, units)`` of an episode file: the datasets under ``/system`` (by their path
    inside it, e.g. ``noll_indices``), and the ``units`` attribute of each of them and of each
    dataset of the first episode (by name), as the file records them. Call it on a file
    :func:`read_episodes` accepted; :class:`StorageError` (one line) if it cannot be read."""
    system: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}

    def units_of(dataset) -> str:
        value = dataset.attrs.get("units", "")
        return value.decode() if isinstance(value, bytes) else str(value)

    try:
        with h5py.File(path, "r") as f:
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
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise StorageError(f"{path}: unreadable or corrupt HDF5 file ({first_line(exc)})") from None
    return system, units


def write_bytes_atomic(path: Path | str, data) -> Path:
    """Write ``data`` (bytes or a buffer, built in memory) atomically with plain file I/O, so that
    a full disk is one ``OSError`` (ENOSPC), whatever library serialised the data."""
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return path


def write_json_atomic(path: Path | str, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    return path


def write_text_atomic(path: Path | str, text: str) -> Path:
    """Write ``text`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def run_metadata(cfg, optics) -> dict[str, Any]:
    """Root attributes every episode file of a run carries: resolved config YAML, seed, and the
    system's metadata (:func:`episode_file_metadata`)."""
    from ..config import to_yaml

    return {"config_yaml": to_yaml(cfg), "seed": int(cfg.seed), **episode_file_metadata(optics)}
