"""Input/output shared by the peer runners (numpy only: each runner runs in its peer's own venv).

IN.npz: xyz (n, 3) float64; optional classification (n,) uint8 (2 = ground) and hag (n,) float.
OUT.npz: labels (n,) int64, 0 = no tree, trees 1..k in input order; info, a JSON string.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np


def parse_args(description: str, extra=None) -> argparse.Namespace:
    """IN OUT [--retuned]; `extra(parser)` adds a runner's own options."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("input", help="IN.npz with xyz and optional classification, hag")
    parser.add_argument("output", help="OUT.npz to write (labels, info)")
    parser.add_argument("--retuned", action="store_true", help="use the documented retune instead of the shipped defaults")
    if extra is not None:
        extra(parser)
    return parser.parse_args()


def fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def load_input(path: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    try:
        data = np.load(path)
    except (OSError, ValueError) as exc:
        fail(f"{path}: cannot read ({exc})")
    if "xyz" not in data:
        fail(f"{path}: no 'xyz' array")
    xyz = np.ascontiguousarray(data["xyz"], dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        fail(f"{path}: xyz must be a non-empty (n, 3) array, got {xyz.shape}")
    cls = data["classification"].astype(np.uint8) if "classification" in data else None
    hag = data["hag"].astype(np.float64) if "hag" in data else None
    for name, arr in (("classification", cls), ("hag", hag)):
        if arr is not None and arr.shape != (len(xyz),):
            fail(f"{path}: {name} has shape {arr.shape}, expected ({len(xyz)},)")
    return xyz, cls, hag


def relabel(raw: np.ndarray, invalid: int | None = None) -> np.ndarray:
    """Map instance ids to 1..k (in increasing order of the raw id); `invalid` and negative ids -> 0 (no tree)."""
    raw = np.asarray(raw).astype(np.int64)
    tree = raw >= 0 if invalid is None else (raw != invalid) & (raw >= 0)
    labels = np.zeros(len(raw), dtype=np.int64)
    if tree.any():
        _, inverse = np.unique(raw[tree], return_inverse=True)
        labels[tree] = inverse + 1
    return labels


def save_output(path: str, labels: np.ndarray, info: dict) -> None:
    labels = np.asarray(labels, dtype=np.int64)
    info = dict(info, n_trees=int(len(np.unique(labels[labels > 0]))))
    directory = os.path.dirname(os.path.abspath(path))
    # temp then rename: a killed runner leaves no partial output
    fd, tmp = tempfile.mkstemp(suffix=".npz", dir=directory)
    os.close(fd)
    try:
        np.savez(tmp, labels=labels, info=np.array(json.dumps(info, default=str)))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
