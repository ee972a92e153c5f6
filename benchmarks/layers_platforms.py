"""The vegetation-layer paper's platform comparison on the four-platform patch of ../shared/data/spanner_4platforms.

Radius 1 m for ALS, 0.5 m for UAS, MLS and TLS (the paper's choice); slices of 0.5 m; height above ground
from the file's ground class (ALS, UAS) or from CSF (MLS, TLS). Prints one table: platform x layer -> mean
of each of the paper's eight features.
    python benchmarks/layers_platforms.py [--data ../shared/data] [--min-points 1000]
"""
import argparse
import time
from pathlib import Path

from forestseg import read
from forestseg.features.geometric import PAPER_FEATURES
from forestseg.layers.vegetation import vegetation_layers

PLATFORMS = [("ALS", "ALS_Clip.laz", 1.0), ("UAS", "UAS_Clip.laz", 0.5), ("MLS", "MLS_Clip.laz", 0.5),
             ("TLS", "TLS_Clip.laz", 0.5)]
SHORT = {"roughness": "rough", "volume_density": "vol_dens", "normal_change_rate": "ncr", "planarity": "plan",
         "linearity": "lin", "sphericity": "spher", "surface_variation": "surf_var", "pca1": "pca1"}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    parser.add_argument("--min-points", type=int, default=1000)
    args = parser.parse_args()
    head = f"{'platform':<8} {'r':>4} {'layer':<7} {'n_points':>9} " + " ".join(f"{SHORT[f]:>9}" for f in PAPER_FEATURES)
    print(head + f" {'borders found':>16} {'s':>6}")
    for platform, name, radius in PLATFORMS:
        cloud = read(Path(args.data) / "spanner_4platforms" / name)
        start = time.perf_counter()
        # ALS is sparse: a 0.5 m slice rarely holds 1000 points there, so it gets a tenth of the minimum
        min_points = args.min_points // 10 if platform == "ALS" else args.min_points
        result = vegetation_layers(cloud, radius, min_points=min_points)
        seconds = time.perf_counter() - start
        borders = ",".join(f"{b:g}" for b in result.borders_detected) or "-"
        table = result.layers
        for i, layer in enumerate(table["layer"]):
            means = " ".join(f"{table[f][i]:9.4g}" for f in PAPER_FEATURES)
            print(f"{platform:<8} {radius:4.1f} {layer:<7} {int(table['n_points'][i]):9d} {means} {borders:>16} {seconds:6.1f}")


if __name__ == "__main__":
    main()
