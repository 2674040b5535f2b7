"""Block classification: the paper's blue rule, the mono equivalent, mixed blocks, bad input."""

import numpy as np
import pytest
from synthetic_scenes import ironbow_like

from pv_thermal_matcher.core.blocks import check_image, classify_blocks, feature_image
from pv_thermal_matcher.core.config import BlockConfig
from pv_thermal_matcher.core.errors import InputError


def _half_hot(shape=(400, 600)) -> np.ndarray:
    gray = np.full(shape, 50, np.uint8)
    gray[:, : shape[1] // 2] = 220
    return gray


def test_blue_rule_marks_hot_half_as_pv():
    rgb = ironbow_like(_half_hot())
    blocks = classify_blocks(rgb, 'rgb8')
    assert blocks.pv.shape == (4, 6)
    assert blocks.pv[:, :3].all() and not blocks.pv[:, 3:].any()
    assert blocks.pv_blocks == 12 and blocks.background_blocks == 12


def test_panels_saturated_to_white_are_pv_too():
    """Auto-ranged palette, panels the hottest in view: pale yellow to white, blue high again."""
    rgb = np.empty((400, 600, 3), np.uint8)
    rgb[:, :300] = (255, 240, 200)  # saturated panels
    rgb[:, 300:] = (120, 30, 140)  # purple ground
    rgb[150:170, :300] = (230, 150, 20)  # a module gap, orange: the blue rule's panel pixels
    assert classify_blocks(rgb, 'rgb8').pv[:, :3].all()
    assert not classify_blocks(rgb, 'rgb8').pv[:, 3:].any()
    paper_only = classify_blocks(rgb, 'rgb8', config=BlockConfig(hot_green_min=256))
    assert paper_only.pv_blocks == 0


def test_bgr_and_mono_rules_agree_with_rgb():
    gray = _half_hot()
    rgb = ironbow_like(gray)
    expected = classify_blocks(rgb, 'rgb8').pv
    assert (classify_blocks(rgb[:, :, ::-1].copy(), 'bgr8').pv == expected).all()
    assert (classify_blocks(gray, 'mono8').pv == expected).all()
    mono16 = gray.astype(np.uint16) * 100 + 3000
    assert (classify_blocks(mono16, 'mono16').pv == expected).all()
    celsius = np.where(gray > 100, 62.0, 28.0).astype(np.float32)
    fixed = BlockConfig(mono_rule='fixed', mono_threshold=45.0)
    assert (classify_blocks(celsius, '32FC1', config=fixed).pv == expected).all()


def test_partly_covered_block_feeds_lines_and_points():
    gray = np.full((200, 200), 50, np.uint8)
    gray[10:40, :] = 220  # a thin row of panels: 30 % of the top blocks
    blocks = classify_blocks(gray, 'mono8')
    assert not blocks.pv[0].any()  # the paper's rule calls the block background ...
    assert blocks.line_mask[20, 100] == 255  # ... but its panel edges still reach the lines
    assert blocks.point_mask[80, 100] == 255  # its ground keeps the points ...
    assert blocks.point_mask[45, 100] == 0  # ... away from the panel border
    assert blocks.line_mask[150, 100] == 0
    assert blocks.partly_covered_blocks == 2


def test_uniform_and_blank_images_give_no_pv_and_no_error():
    for image, enc in ((np.zeros((64, 64), np.uint8), 'mono8'),
                       (np.full((64, 64), 7, np.uint16), 'mono16'),
                       (np.full((64, 64), np.nan, np.float32), '32FC1')):
        blocks = classify_blocks(image, enc)
        assert blocks.pv_blocks == 0
        assert feature_image(image, enc).dtype == np.uint8


def test_radiometric_image_is_stretched_to_8_bit():
    celsius = np.linspace(20, 70, 64 * 64, dtype=np.float32).reshape(64, 64)
    gray = feature_image(celsius, '32FC1')
    assert gray.min() == 0 and gray.max() == 255


@pytest.mark.parametrize(('image', 'encoding'), [
    (np.zeros((64, 64), np.uint16), 'mono8'),
    (np.zeros((64, 64, 3), np.uint8), 'mono8'),
    (np.zeros((64, 64), np.uint8), 'yuv422'),
    (np.zeros((4, 4), np.uint8), 'mono8'),
])
def test_malformed_images_raise_input_error(image, encoding):
    with pytest.raises(InputError):
        check_image(image, encoding)
