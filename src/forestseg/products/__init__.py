"""``forestseg run``: the configuration (:mod:`.config`) and the run that writes every product (:mod:`.run`)."""
