"""Measurement: devkit detection metrics and LT-mAP (``ehope.eval.detection``), Occ-Track
(``ehope.eval.occlusion``). ``eval`` measures and never changes what it measures
(DESIGN.md §8); it is allowed to read the simulator's side table. Submodules are imported
explicitly so that importing ``ehope.eval`` stays cheap.
"""
