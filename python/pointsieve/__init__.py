"""pointsieve: noise and outlier removal for point clouds, the same engine as the CLI.

``denoise(xyz, method="shift", **options)`` judges coordinates in memory and returns the
mask of removed points; ``denoise_files(inputs, output, **options)`` runs the CLI's
``denoise`` on files and returns its JSON report as a dict. The options are the CLI's
flags with underscores (``eps_floor=0.8``, ``min_neighbours=2``; ``lambda_`` and
``class_`` for the Python keywords); errors raise :class:`PointsieveError` with the CLI's
message.
"""

import json
import os
import warnings

import numpy as np

from ._native import DEFAULT_MEMORY, PointsieveError
from . import _native

__all__ = ["denoise", "denoise_files", "PointsieveError", "PointsieveWarning", "DEFAULT_MEMORY"]


class PointsieveWarning(UserWarning):
    """A warning of a run (degenerate input and the like), as the CLI prints them."""


def denoise(xyz, method="shift", *, ignore=None, quantum=None, **options):
    """Judges the points ``xyz`` (an N x 3 array of coordinates) as the CLI would.

    Returns a numpy bool array of N values, True for each removed point.

    ``ignore``: optional bool array of N values: points that take no part (neither judged
    nor anyone's neighbour), as the CLI's ``--ignore-class`` and withheld points.
    ``quantum``: the coordinate step the threshold floor is made of. Pass the LAS file's
    smallest scale factor (``min(las.header.scales)``; several tiles: the largest of
    their smallest scales) to get the CLI's decisions on that file bit for bit; by
    default the step of float64 coordinates, as for a PLY of doubles.
    Other options: the CLI's flags (``k``, ``sigma``, ``passes``, ``threshold``,
    ``eps_floor``, ``clusters``, ``lambda_``, ``mu``, ``iterations``, ``shift``,
    ``smoother``, ``radius``, ``min_neighbours``, ``memory``, ``threads``,
    ``chunk_points``) and ``scratch`` (folder for arrays beyond the memory budget; default
    the system's temporary folder).
    """
    a = np.asarray(xyz)
    if a.ndim != 2 or a.shape[1] != 3:
        raise PointsieveError(f"xyz: must be an N x 3 array, got shape {a.shape}")
    if a.dtype.kind not in "fiu":
        raise PointsieveError(f"xyz: must hold real numbers, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float64)
    ig = None
    if ignore is not None:
        ig = np.asarray(ignore)
        if ig.shape != (a.shape[0],) or ig.dtype.kind != "b":
            raise PointsieveError(
                f"ignore: must be a bool array of {a.shape[0]} values, got shape {ig.shape} of {ig.dtype}"
            )
        ig = np.ascontiguousarray(ig)
    if "scratch" in options and options["scratch"] is not None:
        options["scratch"] = os.fspath(options["scratch"])
    mask, warns = _native.denoise(a, ig, method=method, quantum=quantum, **options)
    for w in warns:
        warnings.warn(w, PointsieveWarning, stacklevel=2)
    return mask


def denoise_files(inputs, output, **options):
    """Runs the CLI's ``denoise`` on ``inputs`` (a path or a list of paths) into ``output``.

    The options are the CLI's flags (``method="sor"``, ``mode="classify"``, ``class_=7``,
    ``ignore_class=[2, 7]``, ``report="r.json"``, ``plot=``, ``map="m.png"``, ``format="copc"``,
    ``verbose=True``, ...). Paths may be str, bytes or path-like. Returns the report as a dict: the
    JSON the CLI writes with ``--report``. Its warnings are also issued as
    :class:`PointsieveWarning`.
    """
    if isinstance(inputs, (str, bytes, os.PathLike)):
        inputs = [inputs]
    # fsdecode: str, bytes and path-like objects alike (bytes as the file system encodes them).
    inputs = [os.fsdecode(i) for i in inputs]
    for key in ("report", "plot", "map", "scratch"):
        if options.get(key) is not None:
            options[key] = os.fsdecode(options[key])
    report = json.loads(_native.denoise_files(inputs, os.fsdecode(output), **options))
    for w in report.get("warnings", []):
        warnings.warn(w, PointsieveWarning, stacklevel=2)
    return report
