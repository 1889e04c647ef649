"""Category names used by SpatialLM for boxes, as plain data.

Provenance (SpatialLM public source, read as reference):

* ``SPATIALLM_59``: the ``--category`` choices of SpatialLM's ``inference.py`` (SpatialLM1.1), the
  59 furniture categories of the SpatialLM dataset. Names use underscores, exactly as they appear
  in the model's ``Bbox(class_name, ...)`` text.
* ``SPATIALLM_EVAL_20``: the ``OBJECTS`` list of SpatialLM's ``eval.py`` (the 20 benchmark classes
  of the SpatialLM-Testset table, "spatiallm20" column of ``benchmark_categories.tsv``). Names use
  spaces: ``eval.py`` maps ``class_name.replace("_", " ")`` through the label mapping first.
* ``LAYOUT_CLASSES``: the layout element kinds of ``eval.py`` (``LAYOUTS``).
* ``ARKITSCENES_17``: the 17 ARKitScenes 3D-detection classes (ARKitScenes paper). SpatialLM's
  FINETUNE.md fine-tunes on ARKitScenes "using a new set of object categories" but the list itself is
  not in SpatialLM's source; this list is from the ARKitScenes dataset definition, with underscores.
"""

from __future__ import annotations

LAYOUT_CLASSES: tuple[str, ...] = ("wall", "door", "window")

SPATIALLM_59: tuple[str, ...] = (
    "sofa",
    "chair",
    "dining_chair",
    "bar_chair",
    "stool",
    "bed",
    "pillow",
    "wardrobe",
    "nightstand",
    "tv_cabinet",
    "wine_cabinet",
    "bathroom_cabinet",
    "shoe_cabinet",
    "entrance_cabinet",
    "decorative_cabinet",
    "washing_cabinet",
    "wall_cabinet",
    "sideboard",
    "cupboard",
    "coffee_table",
    "dining_table",
    "side_table",
    "dressing_table",
    "desk",
    "integrated_stove",
    "gas_stove",
    "range_hood",
    "micro-wave_oven",
    "sink",
    "stove",
    "refrigerator",
    "hand_sink",
    "shower",
    "shower_room",
    "toilet",
    "tub",
    "illumination",
    "chandelier",
    "floor-standing_lamp",
    "wall_decoration",
    "painting",
    "curtain",
    "carpet",
    "plants",
    "potted_bonsai",
    "tv",
    "computer",
    "air_conditioner",
    "washing_machine",
    "clothes_rack",
    "mirror",
    "bookcase",
    "cushion",
    "bar",
    "screen",
    "combination_sofa",
    "dining_table_combination",
    "leisure_table_and_chair_combination",
    "multifunctional_combination_bed",
)

SPATIALLM_EVAL_20: tuple[str, ...] = (
    "curtain",
    "nightstand",
    "chandelier",
    "wardrobe",
    "bed",
    "sofa",
    "chair",
    "cabinet",
    "dining table",
    "plants",
    "tv cabinet",
    "coffee table",
    "side table",
    "air conditioner",
    "dresser",
    "stool",
    "refrigerator",
    "painting",
    "carpet",
    "tv",
)

ARKITSCENES_17: tuple[str, ...] = (
    "cabinet",
    "refrigerator",
    "shelf",
    "stove",
    "bed",
    "sink",
    "washer",
    "toilet",
    "bathtub",
    "oven",
    "dishwasher",
    "fireplace",
    "stool",
    "chair",
    "table",
    "tv_monitor",
    "sofa",
)

#: Named lists, for command-line lookup (``--classes spatiallm59``).
CATEGORY_SETS: dict[str, tuple[str, ...]] = {
    "spatiallm59": SPATIALLM_59,
    "spatiallm20": SPATIALLM_EVAL_20,
    "arkitscenes17": ARKITSCENES_17,
    "layout": LAYOUT_CLASSES,
}

assert len(SPATIALLM_59) == 59 and len(set(SPATIALLM_59)) == 59
assert len(SPATIALLM_EVAL_20) == 20 and len(set(SPATIALLM_EVAL_20)) == 20
assert len(ARKITSCENES_17) == 17
