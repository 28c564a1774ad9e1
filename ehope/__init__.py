"""ehope — Enhanced HOPE: geometry-driven adaptive LiDAR perception.

Pipeline (DESIGN.md §1): points → LID monitor (``ehope.lid``) → route → pillar encoder →
BEV backbone → center head → agents → Grassmannian hypergraph net (``ehope.model``) →
Titans memory → boxes, tracks (``ehope.track``), evaluated by ``ehope.eval``.
"""

__version__ = "0.1.0"
