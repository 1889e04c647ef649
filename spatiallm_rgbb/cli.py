"""Console entry point ``spatiallm-rgbb <command>``."""
