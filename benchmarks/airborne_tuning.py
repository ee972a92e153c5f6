"""How far tuning the CHM settings goes on the real airborne references, and whether it carries to a plot it did
not see.

    PYTHONPATH=src python benchmarks/airborne_tuning.py --random 400      # random joint settings (~6 min)
    PYTHONPATH=src python benchmarks/airborne_tuning.py --climb           # coordinate search, the objective (~2 min)
    PYTHONPATH=src python benchmarks/airborne_tuning.py --climb --target artemis --leave-one-out   # ~10 min

Every setting is scored on the 18 plots of `airborne_trees.py` (its loaders, scorers and summaries, on contexts
prepared once, as its --sweep). --random draws joint settings from GRID. --climb moves one setting at a time from
the defaults to its value of GRID that raises the target most, while every summary stays at or above its --floor,
until a pass over the settings changes nothing. With --leave-one-out the target is the mean F1 of four artemis
plots and the fifth is scored with the setting found: the out-of-sample F1 of tuning on these plots, against the
defaults'.
"""
import argparse
import json
import logging
import random
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))
sys.path.insert(0, str(HERE))

import airborne_trees as A  # noqa: E402

# the values each CHMSegmenter setting is tried at (False: the rule off)
GRID = dict(window=[1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0], blob_window=[False, 0.6, 0.7, 0.8, 0.9, 1.0],
            min_dynamic=[0.0, 0.25, 0.5, 0.6, 0.75, 0.9, 1.0, 1.25], relative_dynamic=[0.0, 0.01, 0.02, 0.03, 0.04],
            smoothing=[0.0, 0.15, 0.25, 0.35, 0.5], th_seed=[0.3, 0.35, 0.4, 0.45, 0.5, 0.55],
            crown_gap=[2.0, 2.5, 3.0, 4.0], crown_reassign=[False, 0.6, 0.65, 0.7, 0.75, 0.8],
            min_crown_area=[0.5, 1.0, 1.5, 2.0, 3.0, 4.0], max_density=[False, 20.0, 25.0, 34.0, 50.0],
            resolution=[0.4, 0.45, 0.5, 0.55, 0.6], low_points_from=[0.5, 1.0, 2.0])
SUMMARIES = {"artemis": "artemis_mean_f1", "flanders": "flanders_mean_f1", "neon": "neon_micro_f1",
             "objective": "objective"}
ARTEMIS = [d for d in A.DATASETS if d.startswith("artemis-")]


class Scorer:
    """Each setting's F1 per plot and summaries, every plot's context prepared once, each setting scored once."""

    def __init__(self):
        self.data = A.prepare(A.DATASETS)
        self.cache = {}

    def __call__(self, settings: dict) -> dict:
        key = json.dumps(settings, sort_keys=True)
        if key not in self.cache:
            rows, s = A.score_settings(self.data, settings)
            self.cache[key] = dict(settings=dict(settings), per={r["dataset"]: r["f1"] for r in rows},
                                   **{name: s[field] for name, field in SUMMARIES.items()})
        return self.cache[key]


def target_of(name: str, plots=None):
    """A scored setting's summary NAME, or with PLOTS the mean F1 of those plots."""
    if plots is not None:
        return lambda r: float(np.mean([r["per"][d] for d in plots]))
    return lambda r: r[name]


def climb(score, target, floors: dict) -> dict:
    """Coordinate search from the defaults: each setting in turn moves to its value of GRID that raises the target
    most while every floor holds; passes over the settings until one changes nothing."""
    best = score({})
    while True:
        start = best
        for name, values in GRID.items():
            current = best["settings"]
            for value in values:
                r = score({**current, name: value})
                if all(r[k] >= v for k, v in floors.items()) and target(r) > target(best) + 1e-4:
                    best = r
        if best is start:
            return best


def describe(r: dict) -> str:
    art = " / ".join(f"{r['per'][d]:.2f}" for d in ARTEMIS)
    return (f"artemis {r['artemis']:.3f} ({art}), flanders {r['flanders']:.3f}, neon {r['neon']:.3f}, "
            f"obj {r['objective']:.3f}: {r['settings'] or 'defaults'}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--random", type=int, metavar="N", help="N random joint settings of GRID")
    parser.add_argument("--seed", type=int, default=0, help="with --random: the draw's seed")
    parser.add_argument("--climb", action="store_true", help="coordinate search from the defaults")
    parser.add_argument("--target", choices=sorted(SUMMARIES), default="objective", help="what --climb raises")
    parser.add_argument("--floor", action="append", default=[], metavar="SUMMARY=F1",
                        help="with --climb: a summary that must stay at or above F1 (repeatable)")
    parser.add_argument("--leave-one-out", action="store_true",
                        help="with --climb: tune on four artemis plots, score the fifth")
    args = parser.parse_args(argv)
    floors = {}
    for text in args.floor:
        name, _, value = text.partition("=")
        if name not in SUMMARIES:
            parser.error(f"--floor {text}: the summaries are {', '.join(sorted(SUMMARIES))}")
        floors[name] = float(value)
    if not (args.random or args.climb):
        parser.error("say --random N or --climb")

    logging.getLogger("forestseg").setLevel(logging.ERROR)  # the coarse grids' "sparse for the CHM" lines, per plot
    score, t0 = Scorer(), time.perf_counter()
    default = score({})
    print(f"defaults: {describe(default)}")
    if args.random:
        rng = random.Random(args.seed)
        drawn = [score({k: rng.choice(v) for k, v in GRID.items()}) for _ in range(args.random)]
        for name in ("objective", "artemis"):
            best = max(drawn, key=target_of(name))
            print(f"best {name} of {args.random} random settings: {describe(best)}")
    if args.climb and not args.leave_one_out:
        print(f"climb ({args.target}, floors {floors or 'none'}): "
              f"{describe(climb(score, target_of(args.target), floors))}")
    if args.climb and args.leave_one_out:
        print("| plot left out | F1 of the setting tuned on the others | defaults | "
              "the others' mean: tuned / defaults | setting |")
        print("|---|---|---|---|---|")
        left = []
        for held in ARTEMIS:
            fit = target_of("artemis", [d for d in ARTEMIS if d != held])
            best = climb(score, fit, floors)
            left.append((best["per"][held], default["per"][held]))
            print(f"| {held} | {best['per'][held]:.3f} | {default['per'][held]:.3f} | "
                  f"{fit(best):.3f} / {fit(default):.3f} | "
                  f"{best['settings'] or 'defaults'} |", flush=True)
        print(f"| **mean** | **{np.mean([a for a, _ in left]):.3f}** | **{np.mean([b for _, b in left]):.3f}** | | |")
    print(f"{len(score.cache)} settings scored in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
