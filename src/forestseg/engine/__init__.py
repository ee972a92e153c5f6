"""A stage over tiles on Dask: the inputs indexed once (:mod:`.retile`), a task per tile and its buffer,
retries, resume and assembly (:mod:`.tiling`)."""
