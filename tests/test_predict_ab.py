"""benchmarks.predict_ab and its A/B patches: the ways run the same model on the same frames."""
import numpy as np
import torch

from benchmarks.bev_layout import contiguous_scatter
from benchmarks.head_sparse import dense_regression
from benchmarks.predict_ab import STAGES, time_ways
from ehope.model.detector import EnhancedHOPE
from ehope.model.head import HeadOutput
from ehope.structures import Frame


def _frames(n=4):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        pts = np.concatenate([rng.uniform(-12, 12, (400, 2)), rng.uniform(-2, 2, (400, 1)),
                              rng.uniform(0, 1, (400, 1)), np.zeros((400, 1))], 1).astype(np.float32)
        out.append(Frame(points=pts, timestamp=i * 100_000, ego_to_global=np.eye(4), lidar_to_ego=np.eye(4),
                         sample_token=f"s{i}", scene_token="c", scene_name="n", frame_index=i, boxes=None, meta={}))
    return out


def _models(config):
    torch.manual_seed(0)
    a = EnhancedHOPE(config).eval()
    b = EnhancedHOPE(config).eval()
    b.load_state_dict(a.state_dict())
    return a, b


def test_dense_regression_patch_gives_the_same_boxes(small_config):
    sparse, dense = _models(small_config())
    seen = []
    real = HeadOutput.code_at

    def spy(self, cells):
        seen.append(self._regression is not None)
        return real(self, cells)
    with torch.no_grad():
        HeadOutput.code_at = spy
        try:
            ab = time_ways({"sparse": sparse, "dense": dense}, {"dense": dense_regression}, _frames(), 2, 1)
        finally:
            HeadOutput.code_at = real
    assert seen == [False, True] * 4  # the patch made the dense map, and only on its way
    assert ab["dense"]["frames_with_same_boxes"] == ab["dense"]["frames"] == 4
    assert ab["dense"]["max_score_diff"] < 1e-5
    assert set(ab["median_ms"]) == {"sparse", "dense"} and set(ab["median_ms"]["dense"]) == set(STAGES) - {"memory"}


def test_contiguous_scatter_patch_gives_the_same_boxes(small_config):
    last, contiguous = _models(small_config())
    ab = time_ways({"channels_last": last, "contiguous": contiguous}, {"contiguous": contiguous_scatter},
                   _frames(3), 0, 0)
    assert ab["contiguous"]["frames_with_same_boxes"] == 3
