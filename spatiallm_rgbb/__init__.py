"""spatiallm-rgbb: coarse semantic (RGBB) injection for SpatialLM-style point-LLM pipelines."""

__version__ = "0.1.0"
