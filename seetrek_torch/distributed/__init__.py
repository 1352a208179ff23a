"""Datasets at scale: a manifest of videos preprocessed by local worker processes or Ray, into resumable records."""

from .manifest import iter_manifest, read_manifest
from .preprocess import ENGINES, BatchSummary, preprocess
from .ray_cluster import LocalRayCluster
from .ray_session import start_local_ray
from .records import FORMATS, read_records

__all__ = ["preprocess", "read_manifest", "iter_manifest", "read_records", "start_local_ray", "LocalRayCluster",
           "BatchSummary", "ENGINES", "FORMATS"]
