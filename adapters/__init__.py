"""Backbone adapters (shipped as ``spatiallm_rgbb.adapters``)."""
