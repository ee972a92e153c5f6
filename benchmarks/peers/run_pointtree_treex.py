"""pointtree's TreeX (TreeXAlgorithm), run as its README shows: xyz in, instance ids out.

    run_pointtree_treex.py IN.npz OUT.npz [--retuned]      (pointtree venv's python)

Shipped: TreeXAlgorithm() with its defaults (the same as its TLS preset). --retuned: the package's own
preset for sparser UAV-borne clouds, TreeXPresetULS. TreeX finds the terrain itself (CSF), so the input's
classification and hag are not passed. No intensities (the benchmark clouds have none), so TreeX skips its
intensity filters, as documented. Single-threaded (num_workers=1, one OpenMP thread), so that runs repeat.
"""
from __future__ import annotations

import os

# single-threaded before numpy/torch load: some of pointtree's OpenMP code ignores num_workers, and with
# several threads the same cloud gave different trees from one process to the next
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ[_var] = "1"

from dataclasses import asdict

import numpy as np

from _runner_io import load_input, parse_args, relabel, save_output

NUM_WORKERS = 1


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    xyz, _, _ = load_input(args.input)
    from pointtree.instance_segmentation import TreeXAlgorithm, TreeXPresetTLS, TreeXPresetULS

    preset = TreeXPresetULS() if args.retuned else TreeXPresetTLS()
    # random_seed defaults to 0, but split over threads the seeded steps gave 3 trees in one run, 4 in others
    algorithm = TreeXAlgorithm(**dict(preset, num_workers=NUM_WORKERS))
    instance_ids, stem_positions, stem_diameters = algorithm(xyz)
    labels = relabel(np.asarray(instance_ids), invalid=-1)
    params = dict(asdict(preset), num_workers=NUM_WORKERS)
    save_output(args.output, labels, dict(peer="pointtree-treex", preset=type(preset).__name__, params=params,
                                          n_stems=int(len(stem_positions))))


if __name__ == "__main__":
    main()
