"""io.write_las_chunks: chunks streamed into one LAS/LAZ file, all or nothing."""
import numpy as np
import pytest

from forestseg import io
from forestseg.core.cloud import PointCloud
from forestseg.core.errors import InputError


def _chunks(cloud, n):
    bounds = np.linspace(0, len(cloud), n + 1).astype(int)
    return (cloud.subset(np.arange(a, b)) for a, b in zip(bounds[:-1], bounds[1:]))


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_chunks_give_the_file_of_the_whole_cloud(synthetic_plot, tmp_path, suffix):
    cloud = synthetic_plot[0].with_fields(HeightAboveGround=(synthetic_plot[0].xyz[:, 2] - 100).astype(np.float32))
    whole = io.read(io.write(cloud, tmp_path / f"whole{suffix}"))
    chunked = io.read(io.write_las_chunks(_chunks(cloud, 4), tmp_path / f"chunked{suffix}"))
    assert len(chunked) == len(cloud)
    np.testing.assert_allclose(chunked.xyz, whole.xyz, rtol=0, atol=1e-9)  # offsets from the first chunk
    assert chunked.attrs.keys() == whole.attrs.keys()
    for name in whole.attrs:
        np.testing.assert_array_equal(chunked[name], whole[name], err_msg=name)
    np.testing.assert_allclose(chunked.xyz, cloud.xyz, atol=0.001)  # within the LAS scale


def test_chunks_refuse_other_formats_and_nothing_to_write(tmp_path):
    with pytest.raises(InputError, match="needs a .las or .laz"):
        io.write_las_chunks([], tmp_path / "out.ply")
    with pytest.raises(InputError, match="nothing to write"):
        io.write_las_chunks(iter([]), tmp_path / "empty.laz")
    assert list(tmp_path.iterdir()) == []  # no file, no temporary left


def test_a_failing_chunk_leaves_no_partial_file(synthetic_plot, tmp_path):
    cloud = synthetic_plot[0]

    def chunks():
        yield cloud.subset(np.arange(100))
        raise RuntimeError("the producer failed")

    target = tmp_path / "out.laz"
    with pytest.raises(RuntimeError, match="producer failed"):
        io.write_las_chunks(chunks(), target)
    assert list(tmp_path.iterdir()) == []
    # an existing file is left as it was
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        io.write_las_chunks(chunks(), target)
    assert target.read_bytes() == b"old" and list(tmp_path.iterdir()) == [target]


@pytest.mark.parametrize("fields", [("first",), ("later",)])
def test_chunks_with_other_fields_are_refused(tmp_path, fields):
    xyz = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    ids = {"treeID": np.arange(1, 11, dtype=np.int32)}
    first = PointCloud(xyz, ids if "first" in fields else {})
    later = PointCloud(xyz + [20.0, 0, 0], ids if "later" in fields else {})
    with pytest.raises(InputError, match="chunk 2 .*treeID"):
        io.write_las_chunks([first, later], tmp_path / "mixed.laz")
    assert list(tmp_path.iterdir()) == []  # nothing written
