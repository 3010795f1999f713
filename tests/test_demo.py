import numpy as np
import pytest

from vismpc.api import SHIPPED, SHIPPED_VIDEO, has_keypoint_models, keypoint_demo


@pytest.mark.slow
def test_shipped_models_load_and_drive_the_keypoint_demo(tmp_path):
    assert has_keypoint_models(SHIPPED) and (SHIPPED_VIDEO / "model.safetensors").exists()
    result = keypoint_demo(tmp_path, steps=3)
    assert result["models"] == str(SHIPPED)
    import imageio.v3 as iio

    frames = iio.imread(result["gif"])
    assert frames.shape[0] == 4  # 3 steps + the final frame, each beside the goal image
    assert np.all(np.isfinite(result["final_error"])) and result["plan_ms"] > 0
