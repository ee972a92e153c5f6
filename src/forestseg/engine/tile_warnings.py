"""The warnings a stage logs while a tile runs, said once by the process that submitted the tiles.

A worker's own log goes nowhere (its stderr is closed and Dask silences it), so what a stage warns of on a
tile (a density too low for the method, a tile without canopy) travels back in the tile's summary. The
submitting process then says each warning once, as the in-memory run would, with the number of tiles that
gave it: the same warning from many tiles is one line, not one line per tile.
"""
from __future__ import annotations

import contextlib
import logging
import threading

log = logging.getLogger("forestseg")


class _Recorder(logging.Handler):
    def __init__(self, thread: int):
        super().__init__(logging.WARNING)
        self.thread, self.records = thread, []

    def emit(self, record):
        if record.thread == self.thread:  # a worker with several threads runs other tiles beside this one
            self.records.append([record.levelno, str(record.msg), record.getMessage()])


@contextlib.contextmanager
def recorded():
    """The package's warnings logged by this thread while the block runs: a list of [level, template,
    message], filled as they come."""
    recorder = _Recorder(threading.get_ident())
    log.addHandler(recorder)
    try:
        yield recorder.records
    finally:
        log.removeHandler(recorder)


def say_once(per_tile: list[list], n_tiles: int) -> None:
    """Log each warning of the tiles (one list of records per tile, in key order) once. Warnings of one
    template from several tiles are one line: the message and in how many tiles it came, or, where the
    tiles' messages differ (a tile's region in it), the first tile's message and how many more said alike."""
    said: dict[tuple, list] = {}
    for records in per_tile:
        mine = {}
        for level, template, message in records:
            mine.setdefault((level, template), message)
        for key, message in mine.items():
            said.setdefault(key, []).append(message)
    for (level, _), messages in said.items():
        message, k = messages[0], len(messages)
        if len(set(messages)) > 1:
            message = f"{message} (and {k - 1} more tile{'s' if k > 2 else ''} alike)"
        elif n_tiles > 1:
            message = f"{message} ({'every tile' if k == n_tiles else f'{k} of {n_tiles} tiles'})"
        log.log(level, "%s", message)
