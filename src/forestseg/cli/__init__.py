"""The command line, built from the declared parameters (:mod:`forestseg.core.params`) and the registries of
:mod:`forestseg.products.config`."""
from .main import main

__all__ = ["main"]
