"""Per-category canonicalisation and dense surface correspondence (FACTS §4, step 1)."""

from .clouds import ObjectCloud, cloud_of, clouds_from_dataset
from .dense import CorrespondenceResult, correspond
from .model import Canonicaliser, CanonicaliserConfig, canonical_rotation
from .train import Checkpoint, TrainConfig, train_canonicaliser

__all__ = ["ObjectCloud", "cloud_of", "clouds_from_dataset", "CorrespondenceResult", "correspond",
           "Canonicaliser", "CanonicaliserConfig", "canonical_rotation", "Checkpoint", "TrainConfig",
           "train_canonicaliser"]
