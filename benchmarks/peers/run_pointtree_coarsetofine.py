"""pointtree's CoarseToFineAlgorithm with its shipped defaults.

    run_pointtree_coarsetofine.py IN.npz OUT.npz      (pointtree venv's python)

The algorithm segments trees from a semantic segmentation (trunk / crown classes), which its users get from
a trained network; none ships with the package. Here a geometric stand-in gives the classes, stated in
`info`: ground = input class 2, else less than 0.3 m above the ground (hag given, or pointtree's own CSF
terrain + DTM, as TreeX uses); trunk = non-ground points 0.3-3 m above ground whose local surface is vertical
(normal of the 20-nearest-neighbour PCA within 25 degrees of horizontal); crown = every other non-ground point.
Single-threaded (num_workers=1, one OpenMP thread): with more, one cloud gave different trees run to run.
"""
from __future__ import annotations

import os

# single-threaded before numpy/torch load: some of pointtree's OpenMP code ignores num_workers, and with
# several threads the same cloud gave different trees from one process to the next
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

import numpy as np
from scipy.spatial import cKDTree

from _runner_io import fail, load_input, parse_args, relabel, save_output

GROUND, TRUNK, CROWN = 0, 1, 2
NUM_WORKERS = 1  # as for TreeX: single-threaded, so that runs repeat exactly
SEMANTIC = dict(ground_height=0.3, trunk_min_height=0.3, trunk_max_height=3.0, k_neighbours=20,
                max_normal_elevation_deg=25.0)


def height_above_ground(xyz: np.ndarray) -> np.ndarray:
    """Terrain as pointtree's TreeX finds it (CSF, then the rasterised DTM), with TreeX's default settings."""
    from pointtree.instance_segmentation import TreeXAlgorithm
    from pointtree.operations import cloth_simulation_filtering, create_digital_terrain_model, distance_to_dtm

    defaults = TreeXAlgorithm(num_workers=NUM_WORKERS)  # only to read its shipped settings
    terrain = cloth_simulation_filtering(
        xyz, classification_threshold=defaults._csf_terrain_classification_threshold,
        resolution=defaults._csf_resolution, rigidness=defaults._csf_rigidness,
        correct_steep_slope=defaults._csf_correct_steep_slope, iterations=defaults._csf_iterations)
    dtm, offset = create_digital_terrain_model(
        xyz[terrain == 0], grid_resolution=defaults._dtm_resolution, k=defaults._dtm_k, p=defaults._dtm_power,
        voxel_size=defaults._dtm_voxel_size, num_workers=defaults._num_workers)
    return distance_to_dtm(xyz, dtm, offset, defaults._dtm_resolution)


def vertical_surface(xyz: np.ndarray, k: int, max_elevation_deg: float) -> np.ndarray:
    """True where the PCA normal of the k nearest neighbours is close to horizontal (a stem-like surface)."""
    if len(xyz) < k:
        return np.zeros(len(xyz), dtype=bool)
    _, idx = cKDTree(xyz).query(xyz, k=k)
    nbrs = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nbrs, nbrs) / k
    _, vecs = np.linalg.eigh(cov)
    normal_z = np.abs(vecs[:, 2, 0])  # eigenvector of the smallest eigenvalue
    return normal_z <= np.sin(np.radians(max_elevation_deg))


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    if args.retuned:
        fail("pointtree-coarsetofine has no documented retune; run it without --retuned")
    xyz, cls, hag = load_input(args.input)
    from pointtree.instance_segmentation import CoarseToFineAlgorithm

    s = SEMANTIC
    hag_source = "given"
    if hag is None:
        hag, hag_source = height_above_ground(xyz), "pointtree CSF + DTM"
    semantic = np.full(len(xyz), CROWN, dtype=np.int64)
    ground = hag < s["ground_height"]
    if cls is not None:
        ground |= cls == 2
    semantic[ground] = GROUND
    band = np.flatnonzero(~ground & (hag >= s["trunk_min_height"]) & (hag <= s["trunk_max_height"]))
    semantic[band[vertical_surface(xyz[band], s["k_neighbours"], s["max_normal_elevation_deg"])]] = TRUNK

    algorithm = CoarseToFineAlgorithm(trunk_class_id=TRUNK, crown_class_id=CROWN, num_workers=NUM_WORKERS)
    instance_ids = algorithm(xyz, semantic)
    labels = relabel(np.asarray(instance_ids), invalid=-1)
    save_output(args.output, labels, dict(peer="pointtree-coarsetofine",
                                          params=f"CoarseToFineAlgorithm defaults, num_workers={NUM_WORKERS}",
                                          semantic_stand_in=s, hag_source=hag_source,
                                          n_trunk_points=int((semantic == TRUNK).sum()),
                                          n_crown_points=int((semantic == CROWN).sum())))


if __name__ == "__main__":
    main()
