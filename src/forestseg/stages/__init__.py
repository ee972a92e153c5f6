"""Stages: one piece of per-point work on a whole cloud or on a tile with its buffer (:mod:`.protocol`), and
the stages of the verbs and of ``forestseg run`` (:mod:`.steps`)."""
from .protocol import WHOLE, Chain, Stage, TileOutput, run_whole
from .steps import ClassifyStage, FeaturesStage, HeightStage, LayersStage, TreesStage

__all__ = ["Stage", "TileOutput", "Chain", "run_whole", "WHOLE", "ClassifyStage", "HeightStage", "FeaturesStage",
           "LayersStage", "TreesStage"]
