"""forestseg.features: brute-force reference, known answers, validation, and agreement with CloudCompare."""
from __future__ import annotations

import math
import os
import shutil
import subprocess

import numpy as np
import pytest

from forestseg.core.errors import EmptyCloudError, InputError, InvalidParameterError
from forestseg.features import geometric
from forestseg.features.geometric import FEATURE_NAMES, PAPER_FEATURES, compute_features

try:
    from _data import shared_data
except ImportError:  # tests/ is not a package
    from _data import shared_data

DBL_EPS = np.finfo(np.float64).eps
FLT_EPS = float(np.finfo(np.float32).eps)


# ----------------------------------------------------------------------------------------------------------
# brute-force reference: CloudCompare's rules written out directly, on a full distance matrix
# ----------------------------------------------------------------------------------------------------------
def _sorted_eig(points):
    cov = np.cov(points.T, bias=True)  # divided by N, centred on the centroid
    w, v = np.linalg.eigh(cov)
    w = np.abs(w)
    order = np.argsort(-w, kind="stable")
    return w[order], v[:, order]


def reference_features(xyz, r):
    n = len(xyz)
    dist = np.sqrt(((xyz[:, None, :] - xyz[None, :, :]) ** 2).sum(-1))
    out = {name: np.full(n, np.nan) for name in FEATURE_NAMES}
    for i in range(n):
        idx = np.flatnonzero(dist[i] <= r)
        cnt = len(idx)
        out["number_of_neighbors"][i] = cnt
        out["volume_density"][i] = cnt / (4.0 / 3.0 * math.pi * r**3)
        if cnt > 3:
            (l1, l2, l3), vec = _sorted_eig(xyz[idx])
            s = l1 + l2 + l3
            if l1 > DBL_EPS:
                out["planarity"][i] = (l2 - l3) / l1
                out["linearity"][i] = (l1 - l2) / l1
                out["sphericity"][i] = l3 / l1
                out["anisotropy"][i] = (l1 - l3) / l1
                out["verticality"][i] = 1.0 - abs(vec[2, 2])
            if s > DBL_EPS:
                out["surface_variation"][i] = l3 / s
                out["pca1"][i] = l1 / s
                out["pca2"][i] = l2 / s
            out["omnivariance"][i] = np.cbrt(l1 * l2 * l3)
            if min(l1, l2, l3) > 0:
                out["eigenentropy"][i] = -(l1 * np.log(l1) + l2 * np.log(l2) + l3 * np.log(l3))
            if cnt > 5 and s >= FLT_EPS:
                out["normal_change_rate"][i] = l3 / s
            # roughness: plane of the neighbours without the query point itself (its index only)
            others = xyz[idx[idx != i]]
            if len(others) == 3:
                a, b, c = others
                normal = np.cross(b - a, c - a)
                if normal @ normal >= FLT_EPS:
                    out["roughness"][i] = abs((xyz[i] - a) @ normal) / np.linalg.norm(normal)
            else:
                (k1, _, _), v2 = _sorted_eig(others)
                if k1 > DBL_EPS:
                    out["roughness"][i] = abs((xyz[i] - others.mean(0)) @ v2[:, 2])
    return out


def _mixed_cloud():
    rng = np.random.default_rng(42)
    random_pts = rng.uniform(0.0, 4.0, (120, 3))
    u = rng.uniform(0.0, 2.0, (80, 2))
    plane = np.column_stack([5 + u[:, 0], u[:, 1], 0.3 * u[:, 0] + 0.1 * u[:, 1] + rng.normal(0, 0.01, 80)])
    t = rng.uniform(0.0, 3.0, 60)
    line = np.column_stack([8 + t, 0.5 * t + rng.normal(0, 0.03, 60), 1 + 0.2 * t + rng.normal(0, 0.008, 60)])
    dups = plane[:10].copy()  # exact duplicates count as neighbours (distance 0)
    tiny = np.array([[20.0, 0, 0.3], [20.0, 0, 0], [20.2, 0, 0], [20.4, 0, 0],    # 3 collinear others
                     [30.0, 0, 0.3], [30.0, 0, 0], [30.2, 0, 0], [30.0, 0.2, 0],  # 3 non-collinear others
                     [40.0, 40, 40]])                                                 # isolated
    return np.vstack([random_pts, plane, line, dups, tiny])


def test_matches_brute_force_reference():
    xyz = _mixed_cloud()
    r = 0.8
    ours = compute_features(xyz, r, FEATURE_NAMES)
    ref = reference_features(xyz, r)
    assert list(ours) == list(FEATURE_NAMES)
    for name in FEATURE_NAMES:
        a = np.asarray(ours[name], dtype=np.float64)
        b = ref[name]
        assert a.shape == (len(xyz),)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=f"{name}: NaN pattern")
        ok = ~np.isnan(b)
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-9, atol=1e-9, err_msg=name)
    # the data exercise every branch: undefined, N == 4 (3-point plane), N > 5, collinear 3-point plane
    nnb = ours["number_of_neighbors"]
    assert (nnb < 4).any() and (nnb == 4).any() and (nnb > 5).any()
    assert np.isnan(ours["roughness"][-9]) and ours["roughness"][-5] == pytest.approx(0.3)


def test_default_features_and_dtypes():
    xyz = _mixed_cloud()
    res = compute_features(xyz, 0.8)
    assert tuple(res) == PAPER_FEATURES == FEATURE_NAMES[:8]
    assert all(v.dtype == np.float64 for v in res.values())
    nnb = compute_features(xyz, 0.8, "number_of_neighbors")["number_of_neighbors"]
    assert np.issubdtype(nnb.dtype, np.integer)


# ----------------------------------------------------------------------------------------------------------
# known answers
# ----------------------------------------------------------------------------------------------------------
def _lattice(n=11):
    i, j = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    return i.ravel(), j.ravel()



def _dense_cloud(lattice: bool, origin=(12.5, 45.25, 7.75)):
    """A blob of 900 points, 300-400 of them within 0.6 m of each (the cells' sums path); with `lattice`, points
    on the borders of thirds of 0.6 m and at exactly 0.6 m from each other, some doubled."""
    blob = np.random.default_rng(5).normal(0.0, 0.35, (900, 3))
    parts = [blob]
    if lattice:
        g = np.arange(-3, 4) * 0.2
        grid = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3)
        parts += [grid, grid[:20]]
    return np.vstack(parts) + origin


@pytest.mark.parametrize("split", [2, 3, 4])
def test_whole_cell_sums_match_the_brute_force_reference(split, monkeypatch):
    monkeypatch.setattr(geometric, "DENSE_SPLITS", ((0.0, split),))
    xyz = _dense_cloud(lattice=False)
    ours = compute_features(xyz, 0.6, FEATURE_NAMES)
    ref = reference_features(xyz, 0.6)
    assert ours["number_of_neighbors"].mean() > 250  # most neighbours come from whole cells
    for name in FEATURE_NAMES:
        a, b = np.asarray(ours[name], dtype=np.float64), ref[name]
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=f"{name}: NaN pattern")
        ok = ~np.isnan(b)
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-7, atol=1e-9, err_msg=name)


@pytest.mark.parametrize("split", [2, 3, 4])
def test_whole_cell_sums_find_the_walks_neighbours_on_cell_borders(split, monkeypatch):
    xyz = _dense_cloud(lattice=True, origin=(512_345.0, 5_123_456.0, 310.0))  # survey coordinates
    monkeypatch.setattr(geometric, "DENSE_SPLITS", ())
    walked = compute_features(xyz, 0.6, FEATURE_NAMES)
    monkeypatch.setattr(geometric, "DENSE_SPLITS", ((0.0, split),))
    summed = compute_features(xyz, 0.6, FEATURE_NAMES)
    np.testing.assert_array_equal(summed["number_of_neighbors"], walked["number_of_neighbors"])
    for name in FEATURE_NAMES[:-1]:
        a, b = summed[name], walked[name]
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=f"{name}: NaN pattern")
        ok = ~np.isnan(b)
        # a cell's offset from a point at 5e6 m is known to ~1e-9 m: far below the fields' float32 (1.2e-4)
        np.testing.assert_allclose(a[ok], b[ok], rtol=1e-6, atol=1e-8, err_msg=name)

def test_horizontal_plane_and_boundary_inclusion():
    i, j = _lattice()
    xyz = np.column_stack([i, j, np.full(i.size, 5.0)])
    res = compute_features(xyz, 1.0, FEATURE_NAMES)  # r exactly equal to the spacing
    nnb = res["number_of_neighbors"]
    edge = (i == 0) | (i == 10) | (j == 0) | (j == 10)
    corner = (i % 10 == 0) & (j % 10 == 0)
    # d == r is a neighbour: self + 4 at distance exactly 1 (diagonals at sqrt(2) are out)
    assert (nnb[~edge] == 5).all() and (nnb[edge & ~corner] == 4).all() and (nnb[corner] == 3).all()
    inner = ~corner
    np.testing.assert_allclose(res["roughness"][inner], 0.0, atol=1e-12)
    np.testing.assert_allclose(res["planarity"][~edge], 1.0, atol=1e-12)
    np.testing.assert_allclose(res["linearity"][~edge], 0.0, atol=1e-12)
    np.testing.assert_allclose(res["sphericity"][inner], 0.0, atol=1e-12)
    np.testing.assert_allclose(res["verticality"][inner], 0.0, atol=1e-12)  # CC: 1 - |normal . z|
    assert (res["planarity"][inner] > 0.3).all()  # T-shaped edge neighbourhoods: 0.375
    # too few neighbours: NaN, never 0
    for name in FEATURE_NAMES[2:13]:
        assert np.isnan(res[name][corner]).all(), name
    assert np.isnan(res["roughness"][corner]).all()
    assert np.isnan(res["normal_change_rate"]).all()  # N <= 5 everywhere
    np.testing.assert_allclose(res["volume_density"], nnb / (4.0 / 3.0 * math.pi))

    res = compute_features(xyz, 1.5, ("normal_change_rate", "number_of_neighbors"))
    assert (res["number_of_neighbors"][~edge] == 9).all()
    np.testing.assert_allclose(res["normal_change_rate"][~edge], 0.0, atol=1e-12)


def test_vertical_plane_and_line():
    i, j = _lattice()
    wall = np.column_stack([np.full(i.size, 2.0), i * 0.2, j * 0.2])
    res = compute_features(wall, 0.45, ("planarity", "verticality", "roughness"))
    ok = ~np.isnan(res["planarity"])
    assert ok.sum() > 100
    np.testing.assert_allclose(res["verticality"][ok], 1.0, atol=1e-12)
    np.testing.assert_allclose(res["roughness"][ok], 0.0, atol=1e-12)

    # steps of (0.375, 0.5, 0), length 0.625, exact in binary: the point 2 steps away is at exactly r = 1.25
    k = np.arange(40, dtype=float)
    line = np.column_stack([1 + 0.375 * k, 2 + 0.5 * k, np.full(k.size, 3.0)])
    res = compute_features(line, 1.25, FEATURE_NAMES)
    nnb = res["number_of_neighbors"]
    assert (nnb[2:-2] == 5).all() and nnb[0] == 3 and nnb[1] == 4
    inner = nnb >= 4
    np.testing.assert_allclose(res["linearity"][inner], 1.0, atol=1e-9)
    np.testing.assert_allclose(res["planarity"][inner], 0.0, atol=1e-9)
    np.testing.assert_allclose(res["pca1"][inner], 1.0, atol=1e-9)
    assert np.isnan(res["linearity"][nnb < 4]).all()
    # 3 collinear other points: CC rejects the plane -> NaN; 4 collinear: any plane through the line -> 0
    assert np.isnan(res["roughness"][nnb == 4]).all()
    np.testing.assert_allclose(res["roughness"][nnb == 5], 0.0, atol=1e-9)


def test_roughness_excludes_only_the_query_point():
    base = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]])
    q = np.array([[0.0, 0, 0.5]])
    # the query point is off the plane z=0 of the other points
    res = compute_features(np.vstack([q, base]), 1.2, ("roughness", "number_of_neighbors"))
    assert res["number_of_neighbors"][0] == 6
    assert res["roughness"][0] == pytest.approx(0.5, abs=1e-12)
    # a duplicate of the query point is a neighbour like any other: the plane now tilts toward it
    res = compute_features(np.vstack([q, q, base]), 1.2, ("roughness", "number_of_neighbors"))
    assert res["number_of_neighbors"][0] == 7
    assert 0.0 < res["roughness"][0] < 0.5


def test_isolated_point_is_nan_with_count_one():
    xyz = np.vstack([_lattice_plane(), [[100.0, 100.0, 100.0]]])
    res = compute_features(xyz, 1.0, FEATURE_NAMES)
    assert res["number_of_neighbors"][-1] == 1
    assert res["volume_density"][-1] == pytest.approx(1 / (4 / 3 * math.pi))
    for name in FEATURE_NAMES[2:13] + ("roughness",):
        assert np.isnan(res[name][-1]), name


def _lattice_plane():
    i, j = _lattice(6)
    return np.column_stack([i, j, np.zeros(i.size)])


def test_input_order_translation_and_threads():
    xyz = _mixed_cloud()
    base = compute_features(xyz, 0.8, FEATURE_NAMES)
    perm = np.random.default_rng(3).permutation(len(xyz))
    permuted = compute_features(xyz[perm], 0.8, FEATURE_NAMES)
    shifted = compute_features(xyz + np.array([470000.0, 3810000.0, 2000.0]), 0.8, FEATURE_NAMES)
    single = compute_features(xyz, 0.8, FEATURE_NAMES, n_jobs=1)
    for name in FEATURE_NAMES:
        # the summation order inside a cell follows the input order: equal to rounding only
        np.testing.assert_allclose(permuted[name], base[name][perm], rtol=1e-9, atol=1e-12, equal_nan=True)
        np.testing.assert_array_equal(single[name], base[name])
        np.testing.assert_allclose(shifted[name], base[name], rtol=1e-7, atol=1e-8, equal_nan=True,
                                   err_msg=name)


def test_far_apart_clusters_use_a_coarser_grid_correctly():
    xyz = _mixed_cloud()
    far = np.vstack([xyz, xyz + 1e7])  # 1e7 / r cells per axis would not fit in the cell key
    a = compute_features(xyz, 0.8, FEATURE_NAMES)
    b = compute_features(far, 0.8, FEATURE_NAMES)
    n = len(xyz)
    for name in FEATURE_NAMES:
        np.testing.assert_allclose(b[name][:n], a[name], rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=name)
        np.testing.assert_allclose(b[name][n:], a[name], rtol=1e-6, atol=1e-6, equal_nan=True, err_msg=name)


# ----------------------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("radius", [0, -1.0, float("nan"), float("inf"), "1", None, True])
def test_bad_radius(radius):
    # the message of the one declaration (FEATURES_PARAMS), as layers and the run configuration give it
    with pytest.raises(InvalidParameterError,
                       match=r"^compute_features: radius must be a number > 0 and <= 1e\+06, got "):
        compute_features(_lattice_plane(), radius)


def test_unknown_feature_lists_valid_names():
    with pytest.raises(InvalidParameterError) as info:
        compute_features(_lattice_plane(), 1.0, ["planarity", "flatness"])
    message = str(info.value)
    assert "flatness" in message and all(name in message for name in FEATURE_NAMES)


@pytest.mark.parametrize("n_jobs", [0, -2, 1.5, "2"])
def test_bad_n_jobs(n_jobs):
    with pytest.raises(InvalidParameterError, match="n_jobs"):
        compute_features(_lattice_plane(), 1.0, n_jobs=n_jobs)


def test_radius_too_small_for_the_data():
    with pytest.raises(InvalidParameterError, match=r"radius 0\.001"):
        compute_features(_lattice_plane(), 0.001)


def test_bad_coordinates():
    with pytest.raises(EmptyCloudError):
        compute_features(np.empty((0, 3)), 1.0)
    with pytest.raises(InputError):
        compute_features(np.zeros((5, 2)), 1.0)
    xyz = _lattice_plane()
    xyz[3, 1] = np.nan
    with pytest.raises(InputError):
        compute_features(xyz, 1.0)


# ----------------------------------------------------------------------------------------------------------
# agreement with CloudCompare itself
# ----------------------------------------------------------------------------------------------------------
CC_FIELDS = {  # our name -> CloudCompare scalar field name (PLY: "scalar_<name>_(<kernel>)")
    "roughness": "Roughness",
    "volume_density": "Volume_density",
    "normal_change_rate": "Normal_change_rate",
    "planarity": "Planarity",
    "linearity": "Linearity",
    "sphericity": "Sphericity",
    "surface_variation": "Surface_variation",
    "pca1": "PCA1",
    # the other CC features, checked the same way
    "pca2": "PCA2",
    "anisotropy": "Anisotropy",
    "omnivariance": "Omnivariance",
    "eigenentropy": "Eigenentropy",
    "verticality": "Verticality",
}
_CC_FEATURE_COMMANDS = {"planarity": "PLANARITY", "linearity": "LINEARITY", "sphericity": "SPHERICITY",
                        "surface_variation": "SURFACE_VARIATION", "pca1": "PCA1", "pca2": "PCA2",
                        "anisotropy": "ANISOTROPY", "omnivariance": "OMNIVARIANCE", "eigenentropy": "EIGENTROPY",
                        "verticality": "VERTICALITY"}

_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
              "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2", "uint16": "<u2",
              "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8"}


def read_binary_ply_vertices(path):
    """The vertex element of a binary little-endian PLY file, as a numpy structured array."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert "format binary_little_endian 1.0" in header, header[:3]
    props, count, in_vertex = [], None, False
    for line in header:
        tok = line.split()
        if tok[:1] == ["element"]:
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                count = int(tok[2])
            else:
                assert count is None, "vertex must be the first element"
        elif tok[:1] == ["property"] and in_vertex:
            props.append((tok[-1], _PLY_TYPES[tok[1]]))
    return np.frombuffer(data, dtype=np.dtype(props), count=count, offset=end)


def _cc_column(vertices, cc_name):
    wanted = f"scalar_{cc_name}_(".lower()
    cols = [c for c in vertices.dtype.names if c.lower().startswith(wanted)]
    assert len(cols) == 1, (cc_name, vertices.dtype.names)
    return vertices[cols[0]].astype(np.float64)


def _near_sphere_boundary(xyz, r):
    """Points having a neighbour whose distance is within float32 rounding of r."""
    from scipy.spatial import cKDTree

    delta = 8 * FLT_EPS * max(float(np.abs(xyz).max()), r)
    tree = cKDTree(xyz)
    outer = tree.query_ball_point(xyz, r + delta, return_length=True)
    inner = tree.query_ball_point(xyz, r - delta, return_length=True)
    return outer != inner


def _run_cloudcompare(xyz, r, tmp_path):
    src = tmp_path / "in.xyz"
    np.savetxt(src, xyz, fmt="%.6f")
    out = tmp_path / "cc.ply"
    kernel = repr(float(r))
    cmd = ["CloudCompare", "-SILENT", "-AUTO_SAVE", "OFF", "-O", str(src)]
    for feature in _CC_FEATURE_COMMANDS.values():
        cmd += ["-FEATURE", feature, kernel]
    cmd += ["-ROUGH", kernel, "-DENSITY", kernel, "-TYPE", "VOLUME", "-CURV", "NORMAL_CHANGE", kernel,
            "-C_EXPORT_FMT", "PLY", "-PLY_EXPORT_FMT", "BINARY_LE", "-SAVE_CLOUDS", "FILE", str(out)]
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen", "HOME": str(tmp_path)}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0 and out.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    return np.loadtxt(src), read_binary_ply_vertices(out)


@pytest.mark.parametrize(
    "folder, clip, radius, crop",
    [
        ("spanner_4platforms", "ALS_Clip.laz", 1.0, None),
        # the full 391k-point UAS clip takes CloudCompare ~75 s on 2 cores: a 10 m x 8 m crop (~63k points)
        ("spanner_4platforms", "UAS_Clip.laz", 0.5, ((8.0, 8.0), (18.0, 16.0))),
        # TLS, ~1,500 neighbours a point (55k points): the whole cells' sums (dense_feature_kernel)
        ("treeiso", "LPine1_demo.laz", 0.5, ((8.0, 5.0), (10.0, 7.0))),
    ],
)
def test_agrees_with_cloudcompare(folder, clip, radius, crop, tmp_path):
    if shutil.which("CloudCompare") is None:
        pytest.skip("CloudCompare is not on PATH")
    laspy = pytest.importorskip("laspy")
    path = shared_data(folder, clip)
    xyz = laspy.read(path).xyz
    xyz = xyz - xyz.min(axis=0)
    if crop is not None:
        (x0, y0), (x1, y1) = crop
        keep = (xyz[:, 0] >= x0) & (xyz[:, 0] < x1) & (xyz[:, 1] >= y0) & (xyz[:, 1] < y1)
        xyz = xyz[keep]
        assert len(xyz) >= 50_000
    xyz, cc = _run_cloudcompare(xyz, radius, tmp_path)  # ours runs on exactly the coordinates CC parsed
    assert len(cc) == len(xyz)
    np.testing.assert_allclose(np.column_stack([cc["x"], cc["y"], cc["z"]]), xyz, atol=1e-4)

    ours = compute_features(xyz, radius, tuple(CC_FIELDS))
    boundary = _near_sphere_boundary(xyz, radius)
    report = []
    for name, cc_name in CC_FIELDS.items():
        a, b = ours[name], _cc_column(cc, cc_name)
        nan_a, nan_b = np.isnan(a), np.isnan(b)
        agree = nan_a & nan_b
        both = ~nan_a & ~nan_b
        agree[both] = np.abs(a[both] - b[both]) <= 2e-5 + 1e-5 * np.abs(b[both])
        frac = agree.mean()
        frac_inner = agree[~boundary].mean()
        report.append(f"{name}: {frac:.4%} (off the r boundary {frac_inner:.4%})")
        # in a dense cloud many points have a neighbour within float32 rounding of r (the LPine1 crop: a fifth)
        assert frac >= 0.99 - boundary.mean(), report[-1]
        # undefined at the same points, except where float32 can move a neighbour across the sphere
        assert not ((nan_a != nan_b) & ~boundary).any(), name
        # off the boundary the only differences are CC's float32 plane normals when l3 ~ l2 (a few 1e-5)
        assert frac_inner >= 0.9995, report[-1]
    print(f"\n{clip} r={radius} n={len(xyz)} boundary={boundary.mean():.2%}: " + "; ".join(report))
