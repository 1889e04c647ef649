"""``spatiallm-rgbb visualize``: a rerun viewer of a cloud, its RGBB code, ground truth and prediction.

* :mod:`.scene`: what is logged (entity paths, colours) for a cloud and a layout, in the input frame;
* :mod:`.rrd`: reading a written ``.rrd`` back (entity paths and instance counts), for tests and checks;
* :mod:`.command`: the command line (SpatialLM's ``visualize.py`` flags plus ``--pred`` and the semantic sources).

rerun-sdk is the optional extra ``[viz]`` (``pip install spatiallm-rgbb[viz]``); nothing here imports it at import
time.
"""

from .rrd import read_rrd
from .scene import ENTITY_PATHS, layout_entities, log_cloud, log_layout

__all__ = ["ENTITY_PATHS", "layout_entities", "log_cloud", "log_layout", "read_rrd"]
