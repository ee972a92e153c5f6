"""pointtree's TreeX (TreeXAlgorithm), run as its README shows: xyz in, instance ids out.

    run_pointtree_treex.py IN.npz OUT.npz [--retuned]      (pointtree venv's python)

Shipped: TreeXAlgorithm() with its defaults (the same as its TLS preset). --retuned: the package's own
preset for sparser UAV-borne clouds, TreeXPresetULS. TreeX finds the terrain itself (CSF), so the input's
classification and hag are not passed. No intensities (the benchmark clouds have none), so TreeX skips its
intensity filters, as documented.
"""
from __future__ import annotations

from dataclasses import asdict

import numpy as np

from _runner_io import load_input, parse_args, relabel, save_output


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    xyz, _, _ = load_input(args.input)
    from pointtree.instance_segmentation import TreeXAlgorithm, TreeXPresetTLS, TreeXPresetULS

    preset = TreeXPresetULS() if args.retuned else TreeXPresetTLS()
    algorithm = TreeXAlgorithm(**preset)  # random_seed defaults to 0: deterministic
    instance_ids, stem_positions, stem_diameters = algorithm(xyz)
    labels = relabel(np.asarray(instance_ids), invalid=-1)
    save_output(args.output, labels, dict(peer="pointtree-treex", preset=type(preset).__name__,
                                          params=asdict(preset), n_stems=int(len(stem_positions))))


if __name__ == "__main__":
    main()
