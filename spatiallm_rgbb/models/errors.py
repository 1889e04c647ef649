"""Errors of the model side that the command line maps to a clear message, importable without torch or
transformers (so that a command's parser and error table load fast)."""


class HostRegistrationError(ImportError):
    """The host's ``model_type`` is not registered with transformers and no package could register it."""
