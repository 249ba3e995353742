"""The on-disk contract of a light-hoi dataset: Arrow schemas, format version, recipe, lock,
info and stats. Imports nothing of the project."""

from .arrow import (
    BPS_DIMS,
    FORMAT_VERSION,
    JOINT_DIMS,
    NUM_JOINTS,
    OBJECT_SCHEMA,
    QUALITY_METRICS,
    SEQUENCE_SCHEMA,
    TABLES,
    schema_hash,
    schema_text,
)
from .errors import ContractError, DatasetError, RecipeError
from .manifest import INFO_FILE, LOCK_FILE, STATS_FILE, FeatureStats, FileEntry, Info, InputEntry, ItemEntry, Lock, RejectedInput, Stats
from .recipe import ObjectSpec, QualitySpec, Recipe, ShardSpec, SourceSpec, SplitSpec

__all__ = [name for name in dir() if not name.startswith("_")]
