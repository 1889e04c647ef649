"""Telling a Hugging Face Hub id from a local path, before anything asks the Hub.

``from_pretrained`` / ``snapshot_download`` treat any string that is not an existing folder as a Hub id and retry
the network for most of a minute before failing. A string no Hub id can be (``./model``, ``/data/m``, ``~/m``,
``a/b/c``, ``out/``) is a local path that does not exist: :func:`check_model_path` says so at once.
"""

from __future__ import annotations

import os
import re
from typing import Union

#: ``org/name`` (or a legacy top-level ``name``): what a Hub repository id looks like
HUB_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*(/[A-Za-z0-9][A-Za-z0-9._-]*)?$")
#: only ``org/name``, the form of every RGBB adapter repository
HUB_ORG_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*/[A-Za-z0-9][A-Za-z0-9._-]*$")


def looks_local(path: Union[str, os.PathLike]) -> bool:
    """Whether ``path`` can only be a local path (no Hub id has this form)."""
    text = os.fspath(path)
    return not HUB_ID.match(text) or ".." in text or "--" in text


def check_model_path(path: Union[str, os.PathLike], flag: str = "-m/--model_path") -> None:
    """Raise at once when ``path`` looks local and does not exist (Hub ids, cached or not, pass untouched).

    Raises:
        FileNotFoundError: names ``flag``, the path and what a Hub id looks like.
    """
    text = os.fspath(path)
    if looks_local(text) and not os.path.exists(os.path.expanduser(text)):
        raise FileNotFoundError(
            f"{flag} {text}: no such folder (a local path; a Hub id looks like 'org/name')"
        )


__all__ = ["HUB_ID", "HUB_ORG_NAME", "check_model_path", "looks_local"]
