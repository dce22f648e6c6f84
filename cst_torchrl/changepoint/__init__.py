"""Online MAP changepoint detection (Fearnhead & Liu's Viterbi recursion with a particle filter)."""

from cst_torchrl.changepoint.alignment import AlignmentBias
from cst_torchrl.changepoint.online import ChangepointDetector, segment_aligned
from cst_torchrl.changepoint.oracle import exact_map_segmentation
from cst_torchrl.changepoint.sor import sor_threshold, stratified_optimal_resample

__all__ = [
    "AlignmentBias",
    "ChangepointDetector",
    "exact_map_segmentation",
    "segment_aligned",
    "sor_threshold",
    "stratified_optimal_resample",
]
