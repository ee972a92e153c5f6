"""The one point-cloud type the stages exchange: float64 xyz plus named attribute arrays."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import EmptyCloudError, InputError, MissingDimensionError


@dataclass
class PointCloud:
    """Points and their fields.

    Parameters
    ----------
    xyz : (n, 3) float64 array
        Coordinates in the file's units (metres for every data set forestseg targets).
    attrs : dict of str -> (n,) array
        Every other dimension, under laspy's names (``intensity``, ``classification``, ...) for standard
        LAS fields and under their own names for extra fields (``treeID``, ``HeightAboveGround``...).
    header : laspy.LasHeader or None
        The source LAS header when the cloud came from LAS/LAZ: scales, offsets, VLRs (CRS) and the
        point format, so that writing keeps every original dimension bit-exact.
    source : str
        Where the cloud came from, for error messages.
    """

    xyz: np.ndarray
    attrs: dict[str, np.ndarray] = field(default_factory=dict)
    header: Any = None
    source: str = "<memory>"

    def __post_init__(self):
        self.xyz = np.ascontiguousarray(self.xyz, dtype=np.float64)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise InputError(f"{self.source}: coordinates must have shape (n, 3), got {self.xyz.shape}")
        n = len(self.xyz)
        for name, values in self.attrs.items():
            if len(values) != n:
                raise InputError(f"{self.source}: field {name!r} has {len(values)} values for {n} points")

    def __len__(self) -> int:
        return len(self.xyz)

    def __contains__(self, name: str) -> bool:
        return name in self.attrs or name in ("x", "y", "z")

    def __getitem__(self, name: str) -> np.ndarray:
        if name in ("x", "y", "z"):
            return self.xyz[:, "xyz".index(name)]
        try:
            return self.attrs[name]
        except KeyError:
            raise MissingDimensionError(
                f"{self.source}: no field {name!r} (fields: {', '.join(['x', 'y', 'z', *self.attrs])})"
            ) from None

    def field_names(self) -> list[str]:
        return ["x", "y", "z", *self.attrs]

    def subset(self, index) -> "PointCloud":
        """A new cloud with the points selected by a boolean mask or an index array."""
        return PointCloud(self.xyz[index], {k: v[index] for k, v in self.attrs.items()}, self.header, self.source)

    def with_fields(self, **fields: np.ndarray) -> "PointCloud":
        """A new cloud sharing this one's arrays, with fields added or replaced."""
        return PointCloud(self.xyz, {**self.attrs, **fields}, self.header, self.source)

    def copy(self) -> "PointCloud":
        return PointCloud(self.xyz.copy(), {k: v.copy() for k, v in self.attrs.items()}, self.header, self.source)

    def check(self, min_points: int = 1) -> "PointCloud":
        """Raise a one-line error for a cloud no step can use: too few points, NaN or infinite coordinates."""
        if len(self) < min_points:
            what = "no points" if len(self) == 0 else f"{len(self)} point(s), at least {min_points} needed"
            raise EmptyCloudError(f"{self.source}: the cloud has {what}")
        bad = ~np.isfinite(self.xyz).all(axis=1)
        if bad.any():
            raise InputError(f"{self.source}: {int(bad.sum())} point(s) have NaN or infinite coordinates")
        return self
