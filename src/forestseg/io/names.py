"""LAS's standard fields under the titles other programs give them in text and PLY files (CloudCompare writes
``Classification``, ``Intensity``, ``R,G,B`` and, in PLY, ``scalar_Classification``): read as the LAS fields they
are, so that a vendor's ground class or the intensity is used and written back as such."""
from __future__ import annotations

import re

import numpy as np

#: the key of a title (lower case, letters and digits only) -> the LAS field, with its type in LAS
STANDARD_FIELDS = {
    "classification": ("classification", np.uint8), "intensity": ("intensity", np.uint16),
    "returnnumber": ("return_number", np.uint8), "numberofreturns": ("number_of_returns", np.uint8),
    "gpstime": ("gps_time", np.float64), "userdata": ("user_data", np.uint8),
    "pointsourceid": ("point_source_id", np.uint16),
    "red": ("red", np.uint16), "green": ("green", np.uint16), "blue": ("blue", np.uint16), "nir": ("nir", np.uint16),
}
_RGB = {"r": "red", "g": "green", "b": "blue"}


def _key(title: str) -> str:
    title = title[len("scalar_"):] if title.lower().startswith("scalar_") else title
    return re.sub(r"[^0-9a-z]", "", title.lower())


def standard_fields(attrs: dict) -> dict:
    """`attrs` with each field whose title names a standard LAS field under that field's name, in its LAS
    type where its values fit it (else as they are: the writer says what does not fit); a title whose field
    is already there keeps its own name. R, G and B together are the colour."""
    keys = {name: _key(name) for name in attrs}
    rgb = {k for k in keys.values() if k in _RGB} == set(_RGB)
    out, taken = {}, set(attrs)
    for name, values in attrs.items():
        key = keys[name]
        target = STANDARD_FIELDS.get(_RGB[key] if rgb and key in _RGB else key)
        if target is None or (target[0] != name and target[0] in taken):
            out[name] = values
            continue
        field, dtype = target
        taken.add(field)
        out[field] = _in_type(np.asarray(values), np.dtype(dtype))
    return out


def _in_type(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype.kind == "f":
        return values.astype(dtype)
    if values.dtype == dtype or not values.size:
        return values
    info = np.iinfo(dtype)
    whole = np.isfinite(values).all() and (values == np.round(values)).all()
    if whole and values.min() >= info.min and values.max() <= info.max:
        return values.astype(dtype)
    return values
