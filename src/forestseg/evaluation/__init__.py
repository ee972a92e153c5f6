"""Scores of a segmentation against a reference: point IoU (FOR-instance) or stem positions (:mod:`.matching`)."""
from .matching import detection_scores, evaluate_cloud, evaluate_tree_list, match_instances, match_positions

__all__ = ["evaluate_cloud", "evaluate_tree_list", "match_instances", "match_positions", "detection_scores"]
