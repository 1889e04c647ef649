"""Hook objects (shipped as ``spatiallm_rgbb.hooks``)."""
