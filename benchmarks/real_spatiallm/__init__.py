"""The real-SpatialLM checker, split along its steps (run it as ``python benchmarks/check_real_spatiallm.py``).

- :mod:`.env`: arguments, importing SpatialLM, the versions table, the tiny real host, the box-room scenes;
- :mod:`.context`: the shared inputs and helpers of the checks;
- :mod:`.checks_model` (1-5), :mod:`.checks_state` (6-10): the plugin's invariants on the real host;
- :mod:`.checks_infer` (11-13): ``spatiallm-rgbb infer --compat`` on a tiny real checkpoint folder;
- :mod:`.checks_lora` (14): ``apply_lora``, a train step and the bundle round trip with the installed peft;
- :mod:`.runner`: order, PASS / FAIL lines, JSON report.
"""
