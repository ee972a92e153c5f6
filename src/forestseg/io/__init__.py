"""Reading and writing point clouds: LAS/LAZ (laspy + lazrs), PLY, x y z text/CSV and .npy; tables as CSV.

One format per file (:mod:`.las`, :mod:`.ply`, :mod:`.text`, :mod:`.npy`; :mod:`.las_header` checks a LAS
header against its file), :func:`read` and :func:`write` choose one by the extension (:mod:`.files`), and
:mod:`.tables` writes CSV tables. Every write goes to a temporary file beside the target and is renamed into
place (:func:`atomic_path`), so an interrupted or failed write never leaves a partial output file.
"""
from ..core.outputs import atomic_path  # the one atomic-write helper; re-exported for the writers
from .filetypes import LAS_SUFFIXES, SUFFIXES, TEXT_SUFFIXES, file_type
from .files import read, write
from .las import iter_chunks, las_to_cloud, write_las_chunks
from .las_header import check_las_file, check_las_header, extra_no_data
from .tables import table_csv, write_table_csv, write_table_parts_csv

__all__ = ["read", "write", "iter_chunks", "write_las_chunks", "las_to_cloud", "check_las_header", "check_las_file",
           "extra_no_data",
           "file_type", "SUFFIXES", "LAS_SUFFIXES", "TEXT_SUFFIXES", "table_csv", "write_table_csv", "write_table_parts_csv", "atomic_path"]
