"""The cloth-simulation ground filter (CSF) and the verb ``classify_ground``."""
from __future__ import annotations

import contextlib
import ctypes
import glob
import os
import sys
import threading

import numpy as np

from ..core import limits
from ..core.params import Configurable, Param, check_family
from ..core.cloud import PointCloud
from ..core.errors import EmptyCloudError, InvalidParameterError
from .classes import GROUND, NOISE_CLASSES, UNCLASSIFIED, point_classes


class CSF(Configurable):
    """Cloth simulation ground filter (Zhang et al. 2016) through the ``cloth-simulation-filter`` package.

    Parameters: :attr:`PARAMS`; ``CSF.preset("flat" | "steep" | "default")`` applies :attr:`PRESETS`.
    """

    PARAMS = (
        # finer than 1 cm only multiplies the cloth's cells (and crashes the C++ library)
        Param("cloth_resolution", float, 1.0, "cloth grid spacing", unit="m", low=0.01),
        Param("rigidness", int, 1, "cloth stiffness: 1 soft (follows slopes), 2 or 3 stiff (flat terrain)",
              choices=(1, 2, 3)),
        Param("class_threshold", float, 0.5, "points closer than this to the cloth are ground", unit="m",
              low=0, low_open=True),
        Param("time_step", float, 0.65, "simulation time step", low=0, low_open=True),
        Param("iterations", int, 500, "maximum simulation iterations", low=1),
        Param("slope_smooth", bool, True, "post-process the cloth on steep slopes"),
        Param("detrend", bool, True, "let the cloth fall on the cloud with the terrain's mean slope taken out (a "
              "plane through the lowest point of every 5 m cell): a cloth hangs above the upper side of a slope"),
    )
    PRESETS = {
        # The defaults: a soft cloth with slope post-processing, falling on the detrended cloud (chosen on
        # the ISPRS filter-test samples: README, benchmarks/ground.py).
        "default": {},
        # Flat forest floor: the CSF authors' stiff cloth for flat terrain, finer grid.
        "flat": dict(cloth_resolution=0.5, rigidness=3, slope_smooth=False),
        # Steep terrain (lidR book settings): a larger time step lets the cloth follow slopes, at the cost of
        # more vegetation taken as ground on gentle terrain.
        "steep": dict(class_threshold=1.0, time_step=1.0),
    }
    family = "ground"
    MAX_CLOTH_CELLS = limits.MAX_CLOTH_CELLS

    def ground_mask(self, xyz: np.ndarray) -> np.ndarray:
        # the C++ library aborts the process (bad_alloc, length_error) on a cloth it cannot allocate
        extent = np.ptp(xyz[:, :2], axis=0) if len(xyz) else np.zeros(2)
        cells = float(np.prod(extent / float(self.cloth_resolution) + 3.0))
        if cells > self.MAX_CLOTH_CELLS:
            raise InvalidParameterError(
                f"CSF: a cloth over {extent[0]:.6g} x {extent[1]:.6g} m at {self.cloth_resolution:g} m has about "
                f"{cells:.3g} cells (at most {self.MAX_CLOTH_CELLS:.3g}); use a coarser cloth_resolution or tiles")
        settings = {"slope_smooth": bool(self.slope_smooth), "cloth_resolution": float(self.cloth_resolution),
                    "rigidness": int(self.rigidness), "class_threshold": float(self.class_threshold),
                    "time_step": float(self.time_step), "iterations": int(self.iterations)}
        # The cloth is built in single precision internally: centre the coordinates first.
        local = xyz - xyz.min(axis=0)
        if self.detrend:
            slope_x, slope_y, offset = terrain_plane(local)
            local[:, 2] -= local[:, 0] * slope_x + local[:, 1] * slope_y + offset
        n = len(local)
        local = np.vstack([local, stand_ins(local, float(self.cloth_resolution), FAR_FROM_POINTS)])
        # the C++ filter holds the GIL for its whole run (minutes on a fine cloth): in the main thread, where
        # Ctrl-C and SIGTERM are handled, a large cloth runs in a child process that the signal ends
        if cells > CHILD_CLOTH_CELLS and threading.current_thread() is threading.main_thread():
            ground = _csf_in_child(settings, local)
        else:
            ground = _csf_ground(settings, local)
        mask = np.zeros(len(xyz), dtype=bool)
        mask[ground[ground < n]] = True
        return mask


#: A cloth cell farther than this (m) from every point gets a stand-in point (:func:`stand_ins`): the C++
#: library fills each empty cell by searching outwards from it, a cost that grows with the square of a gap's
#: area (water, gaps between flight lines, an extract of vegetation only: SA1's 154 k points over 842 x 2193 m
#: ran for more than 16 minutes at 1 m, 34 s with them). Far enough that no cloth near the points changes.
FAR_FROM_POINTS = 20.0


def stand_ins(xyz: np.ndarray, cell: float, far: float) -> np.ndarray:
    """(m, 3) points for CSF only, never in its output: one at the centre of each `cell`-wide cell farther than
    `far` from every cell that holds a point of `xyz` (cells from the points' minimum), at the lowest height of
    the nearest such cell, where the library's own search of the gap would find the cloth's height."""
    from scipy import ndimage

    none = np.zeros((0, 3))
    if not len(xyz):
        return none
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    ij = np.floor((xyz[:, :2] - lo) / cell).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 1)
    lowest = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(lowest, ij[:, 0] * shape[1] + ij[:, 1], xyz[:, 2])
    lowest = lowest.reshape(shape)
    empty = np.isinf(lowest)
    if not empty.any():
        return none
    distance, (near_i, near_j) = ndimage.distance_transform_edt(empty, return_indices=True)
    far_i, far_j = np.nonzero(distance * cell > far)
    if not len(far_i):
        return none
    centre = lo + (np.column_stack([far_i, far_j]) + 0.5) * cell
    return np.column_stack([np.minimum(centre, hi), lowest[near_i[far_i, far_j], near_j[far_i, far_j]]])


CHILD_CLOTH_CELLS = 200_000  # about 2 s of cloth simulation: larger cloths run in a child process


def _csf_ground(settings: dict, local: np.ndarray) -> np.ndarray:
    """The indices of the ground points of CSF with `settings` on the centred points `local`."""
    library = csf_module()
    csf = library.CSF()
    csf.params.bSloopSmooth = settings["slope_smooth"]
    csf.params.cloth_resolution = settings["cloth_resolution"]
    csf.params.rigidness = settings["rigidness"]
    csf.params.class_threshold = settings["class_threshold"]
    csf.params.time_step = settings["time_step"]
    csf.params.interations = settings["iterations"]  # sic: the package's spelling
    csf.setPointCloud(np.ascontiguousarray(local))
    ground, other = library.VecInt(), library.VecInt()
    with _silenced_stdout(), _one_openmp_thread():  # the C++ library prints its progress on stdout
        csf.do_filtering(ground, other, False)  # False: do not write cloth_nodes.txt
    return np.asarray(ground, dtype=np.int64)


_CHILD = """
import json, os, sys
import numpy as np
from forestseg.preprocessing.ground import _csf_ground
settings = json.loads(sys.stdin.buffer.readline())
n = settings.pop("n")
local = np.frombuffer(sys.stdin.buffer.read(n * 24), np.float64).reshape(n, 3).copy()
out = os.fdopen(os.dup(1), "wb")
os.dup2(2, 1)
out.write(_csf_ground(settings, local).astype("<i8").tobytes())
out.close()
"""


def _csf_in_child(settings: dict, local: np.ndarray) -> np.ndarray:
    """:func:`_csf_ground` in a child process: the parent waits in short steps, so that a signal is
    handled within a fraction of a second and ends the child (its own session: a Ctrl-C to the terminal
    reaches only the parent)."""
    import json
    import subprocess
    import tempfile

    package = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([package, *filter(None, [os.environ.get("PYTHONPATH")])])}
    # the points go through an unnamed temporary file: communicate() cannot resume writing a pipe after a
    # timeout, and it is called in short steps here
    with tempfile.TemporaryFile() as points:
        points.write((json.dumps({**settings, "n": len(local)}) + "\n").encode())
        points.write(np.ascontiguousarray(local, "<f8").tobytes())
        points.seek(0)
        child = subprocess.Popen([sys.executable, "-c", _CHILD], stdin=points, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, env=env, start_new_session=True)
    try:
        while True:
            try:
                out, err = child.communicate(timeout=0.2)
                break
            except subprocess.TimeoutExpired:
                continue
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    if child.returncode != 0:
        last = (err.decode(errors="replace").strip().splitlines() or ["no message"])[-1]
        raise RuntimeError(f"CSF failed (its process ended with code {child.returncode}: {last})")
    return np.frombuffer(out, "<i8").astype(np.int64)


def lowest_per_cell(xyz: np.ndarray, cell: float) -> np.ndarray:
    """The lowest point of each `cell`-sized cell (cells on multiples of `cell`), in cell order: the nodes of
    :func:`ground_model`. The nodes of the parts of a cloud, thinned again, are the nodes of the cloud."""
    ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0) if len(ij) else 0
    # one sort of one key (cells row-major in x, then y): a three-key lexsort is about 3 times slower
    cells, cell_of = np.unique(ij[:, 0] * (int(ij[:, 1].max(initial=0)) + 1) + ij[:, 1], return_inverse=True)
    cell_of = cell_of.ravel()
    lowest_z = np.full(len(cells), np.inf)
    np.minimum.at(lowest_z, cell_of, xyz[:, 2])
    at_lowest = np.flatnonzero(xyz[:, 2] == lowest_z[cell_of])
    _, first = np.unique(cell_of[at_lowest], return_index=True)  # of equal lowest points, the first
    return xyz[at_lowest[first]]


def terrain_plane(xyz: np.ndarray, cell: float = 5.0):
    """The plane through the lowest point of every `cell`-wide column, refitted without the columns whose
    lowest point lies well above it (canopy where no ground was seen). Returns (dz/dx, dz/dy, z at x = y = 0)."""
    lowest = lowest_per_cell(xyz, cell)
    design = np.column_stack([lowest[:, :2], np.ones(len(lowest))])
    keep = np.ones(len(lowest), dtype=bool)
    coef = np.array([0.0, 0.0, float(np.median(lowest[:, 2]))])
    for _ in range(3):
        if keep.sum() < 3:
            break
        coef = np.linalg.lstsq(design[keep], lowest[keep, 2], rcond=None)[0]
        above = lowest[:, 2] - design @ coef
        keep = above < np.percentile(above, 90) + 0.5
    return float(coef[0]), float(coef[1]), float(coef[2])


_CSF_MODULE = None
OPENMP_RUNTIMES = []  # the OpenMP runtimes CSF may use (its bundled libgomp, else the system's)


@contextlib.contextmanager
def _silenced_stdout():
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def csf_module():
    """Import CSF and find its OpenMP runtime (see :func:`_one_openmp_thread`)."""
    global _CSF_MODULE
    if _CSF_MODULE is None:
        import CSF as csf_module

        libs = glob.glob(os.path.join(os.path.dirname(csf_module.__file__), "cloth_simulation_filter.libs", "libgomp*"))
        for lib in libs or ["libgomp.so.1"]:
            try:
                runtime = ctypes.CDLL(lib)
                runtime.omp_get_max_threads.restype = ctypes.c_int
                runtime.omp_set_num_threads.argtypes = [ctypes.c_int]
                OPENMP_RUNTIMES.append(runtime)
            except (OSError, AttributeError):
                continue
        _CSF_MODULE = csf_module
    return _CSF_MODULE


def _openmp_runtimes() -> list:
    """CSF's bundled OpenMP runtime and the one the process's global scope resolves ``omp_*`` to. Once
    torch is imported its libgomp is global, and CSF's parallel loops bind to it, not to the bundled one:
    pinning only the bundled runtime left CSF on two threads (ground classes differed between calls)."""
    runtimes = list(OPENMP_RUNTIMES)
    try:
        process = ctypes.CDLL(None)
        process.omp_get_max_threads.restype = ctypes.c_int
        process.omp_set_num_threads.argtypes = [ctypes.c_int]
        runtimes.append(process)
    except (OSError, AttributeError):  # no OpenMP runtime in the global scope
        pass
    return runtimes


@contextlib.contextmanager
def _one_openmp_thread():
    """CSF's parallel loop is racy: run it on one OpenMP thread. The OpenMP thread count is a per-thread
    setting, so it is set around every call, in the calling thread (a Dask worker thread, say), and put back;
    the runtimes are looked up at every call, as a library imported later (torch) can change them."""
    runtimes = _openmp_runtimes()
    previous = [runtime.omp_get_max_threads() for runtime in runtimes]
    for runtime in runtimes:
        runtime.omp_set_num_threads(1)
    try:
        yield
    finally:
        for runtime, threads in reversed(list(zip(runtimes, previous))):
            runtime.omp_set_num_threads(threads)


def classify_ground(cloud: PointCloud, algorithm=None) -> PointCloud:
    """Rewrite Classification: 2 ground, 1 other; points already flagged as noise (7, 18) stay noise."""
    algorithm = CSF() if algorithm is None else algorithm
    check_family(algorithm, "ground", "classify_ground")
    cloud.check()
    classification = point_classes(cloud)
    noise = np.isin(classification, NOISE_CLASSES)
    candidates = np.flatnonzero(~noise)
    if len(candidates) < 3:
        raise EmptyCloudError(f"{cloud.source}: ground filter needs at least 3 points that are not noise")
    ground = np.zeros(len(cloud), dtype=bool)
    ground[candidates] = algorithm.ground_mask(cloud.xyz[candidates])
    out = np.where(noise, classification, np.where(ground, GROUND, UNCLASSIFIED)).astype(np.uint8)
    return cloud.with_fields(classification=out)
