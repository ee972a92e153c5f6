"""Small stands whose trees are known, shared by the tests of the trees and of the run."""
from __future__ import annotations

import numpy as np

from forestseg import PointCloud

#: a dozen returns of something small apart from the crown of :func:`dome_with` (too many for isolated noise)
STRAY = np.column_stack([8.0 + 0.1 * (np.arange(12) % 4), 8.0 + 0.1 * (np.arange(12) // 4), np.full(12, 6.0)])


def dome_with(extra: np.ndarray) -> tuple[PointCloud, int]:
    """A 15 m crown over classified ground, with the vegetation points `extra` beside it; and where they start."""
    g = np.arange(-6.0, 6.0, 0.25)
    xy = np.column_stack([a.ravel() for a in np.meshgrid(g, g)])
    height = 15.0 - 0.2 * (xy ** 2).sum(axis=1)
    crown = np.column_stack([xy, height])[height > 2.5]
    ground = np.column_stack([xy, np.zeros(len(xy))])
    cls = np.r_[np.ones(len(crown) + len(extra), np.uint8), np.full(len(ground), 2, np.uint8)]
    return PointCloud(np.vstack([crown, extra, ground]), {"classification": cls}), len(crown)
