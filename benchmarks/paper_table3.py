"""The GAE paper's Table 3 on synthetic stand-ins for its seven plots (Table 1).

Each plot is a 30 m synthetic plantation built from the paper's Table 1 (species habit, DBH, height, stand
density), backpack-like density; segmented with the default and the paper presets and scored as in the
paper's Eq. 5 (trees matched one to one to the true stem positions, 2 m / 3 m tolerances). Printed beside the
paper's Table 3. The paper preset's 250 epochs take about 20 min per plot on 2 cores: use --paper-epochs.
    python benchmarks/paper_table3.py [--density 1000] [--paper-epochs 250] [--plots 1,2,3]
"""
import argparse
import time

import numpy as np

from forestseg import PointCloud
from forestseg.evaluation.matching import match_instances, match_positions
from forestseg.testing.synth import make_plot
from forestseg.trees import GAESegmenter, segment_trees

# plot: species, DBH (cm), H (m), stand density (1/ha)  -- the paper's Table 1
TABLE1 = {1: ("poplar", 36.4, 31.4, 256), 2: ("dawn redwood", 30.6, 29.4, 489), 3: ("dawn redwood", 30.7, 26.7, 233),
          4: ("poplar", 39.7, 36.1, 222), 5: ("dawn redwood", 27.6, 22.8, 578), 6: ("poplar", 36.4, 26.9, 156),
          7: ("poplar", 22.1, 21.3, 444)}
# plot: TP, segmented trees, R, P, F1 (%)  -- the paper's Table 3
TABLE3 = {1: (20, 23, 86.9, 95.2, 91.2), 2: (37, 44, 84.1, 92.5, 88.1), 3: (21, 29, 72.4, 87.5, 79.2),
          4: (18, 20, 90.0, 94.7, 92.3), 5: (50, 52, 96.2, 92.5, 94.3), 6: (11, 14, 78.6, 84.6, 81.5),
          7: (36, 40, 90.0, 90.0, 90.0)}
HABIT = {"poplar": "broadleaf", "dawn redwood": "conifer"}


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--density", type=float, default=1000.0, help="points per m2 [1000]")
    parser.add_argument("--paper-epochs", type=int, default=250)
    parser.add_argument("--plots", default="1,2,3,4,5,6,7")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    presets = {"default": GAESegmenter(preset="default", seed=args.seed),
               "paper": GAESegmenter(preset="paper", seed=args.seed, epochs=args.paper_epochs)}
    print(f"{'plot':>4} {'species':<13} {'preset':<8} {'TP':>4} {'seg':>4} {'R %':>6} {'P %':>6} {'F1 %':>6} "
          f"{'F1 IoU':>7} {'s':>6} | paper: {'TP':>3} {'seg':>4} {'R %':>5} {'P %':>5} {'F1 %':>5}")
    for plot in map(int, args.plots.split(",")):
        species, dbh, height, density = TABLE1[plot]
        cloud, stems = make_plot(seed=args.seed + plot, kind="plantation", platform="mls", density=args.density,
                                 species=HABIT[species], stems_per_ha=density, mean_height=height, mean_dbh=dbh)
        truth = cloud["treeID"]
        unlabelled = PointCloud(cloud.xyz, {"classification": cloud["classification"]})
        for name, algorithm in presets.items():
            start = time.perf_counter()
            labelled, table = segment_trees(unlabelled, algorithm)
            seconds = time.perf_counter() - start
            r = match_positions(np.column_stack([table["x"], table["y"]]), table["height"],
                                np.column_stack([stems["x"], stems["y"]]), stems["height"])
            iou = match_instances(labelled["treeID"], truth)
            paper = TABLE3[plot]
            print(f"{plot:>4} {species:<13} {name:<8} {r['tp']:>4} {len(table['treeID']):>4} {100 * r['recall']:6.1f} "
                  f"{100 * r['precision']:6.1f} {100 * r['f1']:6.1f} {iou['f1']:7.3f} {seconds:6.0f} | "
                  f"{paper[0]:>9} {paper[1]:>4} {paper[2]:5.1f} {paper[3]:5.1f} {paper[4]:5.1f}", flush=True)


if __name__ == "__main__":
    main()
