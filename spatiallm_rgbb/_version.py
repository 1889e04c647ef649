"""The package version, in a leaf module (no imports): pyproject.toml reads it, and the modules that write it into
their artefacts (``adapter_io``) or print it (``cli``) import it from here, not from the package ``__init__``."""

__version__ = "0.1.0"
