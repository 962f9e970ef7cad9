"""The content-addressed stage cache: stage declarations, the store, hashing."""

from crowdflow.cache.stage import Artifact, Stage, StageResult, run_stage
from crowdflow.cache.store import Store, default_store

__all__ = ["Artifact", "Stage", "StageResult", "Store", "default_store", "run_stage"]
