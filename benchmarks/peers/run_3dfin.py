"""3DFin (dendromatics) through its own command line, `3DFin cli`, with the parameter file it ships.

    run_3dfin.py IN.npz OUT.npz [--retuned]      (3dfin venv's python)

The cloud is written as LAS. With `hag` given it goes in as 3DFin's Z0 field (an already normalised cloud,
as 3DFin documents); without it 3DFin normalises with its own CSF (`--normalize`). 3DFin gives every point
the id of its nearest stem axis, ground included; ground points (input class 2, or under 0.3 m of the Z0
used) are set to 0 here, since no tree owns them. --retuned: the documented expert knobs for stems that
fill fewer voxels than 3DFin's TLS defaults expect (see RETUNE).
"""
from __future__ import annotations

import configparser
import os
import subprocess
import sys
from importlib import resources
from pathlib import Path

import laspy
import numpy as np

from _runner_io import fail, load_input, parse_args, relabel, save_output

NO_ID = 100000  # dendromatics' id for points farther than maximum_d from every axis
GROUND_Z0 = 0.3
NO_STEM_MESSAGES = ("need at least one array to concatenate", "too small to be considered potential stems")
# stripe voxels 0.02 -> 0.04 m and 1000 -> 500 voxels per stem (the low end of the documented 500-3000),
# for stems scanned sparser than 3DFin's dense-TLS defaults
RETUNE = {"expert": {"res_xy_stripe": "0.04", "res_z_stripe": "0.04", "number_of_points": "500"}}


def main() -> None:
    args = parse_args(__doc__.splitlines()[0])
    xyz, cls, hag = load_input(args.input)
    work = Path(os.path.dirname(os.path.abspath(args.output))) / "3dfin_work"
    out_dir = work / "out"
    out_dir.mkdir(parents=True, exist_ok=True)

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.offsets = xyz.min(0)
    header.scales = np.array([0.001, 0.001, 0.001])
    if hag is not None:
        header.add_extra_dim(laspy.ExtraBytesParams(name="Z0", type=np.float64))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if hag is not None:
        las.Z0 = hag
    las.write(work / "cloud.las")

    config = configparser.ConfigParser()
    config.read_string(resources.files("three_d_fin").joinpath("3DFinconfig.ini").read_text())
    if args.retuned:
        for section, values in RETUNE.items():
            for key, value in values.items():
                config[section][key] = value
    with open(work / "params.ini", "w") as fh:
        config.write(fh)

    exe = Path(sys.executable).with_name("3DFin")
    cmd = [str(exe), "cli", str(work / "cloud.las"), str(out_dir), str(work / "params.ini"), "--export_txt"]
    if hag is None:
        cmd.append("--normalize")
    proc = subprocess.run(cmd, cwd=work, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          env=dict(os.environ, QT_QPA_PLATFORM="offscreen"))
    result = out_dir / "cloud_tree_ID_dist_axes.las"
    if proc.returncode != 0 or not result.exists():
        print(proc.stdout[-3000:], file=sys.stderr)
        if any(m in proc.stdout for m in NO_STEM_MESSAGES):
            # 3DFin stops when its stripe holds no stem: that is a result (no trees), not a crash
            labels = np.zeros(len(xyz), dtype=np.int64)
            save_output(args.output, labels, dict(peer="3dfin", retuned=args.retuned, params=_params(config),
                                                  normalised_by="given hag" if hag is not None else "3DFin CSF",
                                                  warning="3DFin found no stem in its stripe: "
                                                  + proc.stdout.strip().splitlines()[-1][:300]))
            return
        fail(f"3DFin cli exited {proc.returncode}")
    out = laspy.read(result)
    if len(out.points) != len(xyz):
        fail(f"3DFin returned {len(out.points)} points for {len(xyz)}")
    tree_id = np.asarray(out.tree_ID, dtype=np.int64)
    z0 = hag if hag is not None else np.asarray(out.Z0, dtype=np.float64)
    ground = z0 < GROUND_Z0
    if cls is not None:
        ground |= cls == 2
    tree_id[ground | (tree_id == NO_ID)] = -1
    labels = relabel(tree_id, invalid=-1)
    save_output(args.output, labels, dict(peer="3dfin", retuned=args.retuned, params=_params(config),
                                          normalised_by="given hag" if hag is not None else "3DFin CSF"))


def _params(config: configparser.ConfigParser) -> dict:
    return {section: dict(config[section]) for section in config.sections()}


if __name__ == "__main__":
    main()
