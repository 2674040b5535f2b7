"""Rendered images: the paper's block rule on dense arrays, palettes, camera realism."""

import numpy as np
import pytest

from pv_thermal_matcher.core.config import BlockConfig
from pv_thermal_matcher.sim.render import PALETTE_ENCODINGS, RenderConfig, Renderer, ironbow_lut
from pv_thermal_matcher.sim.scene import KIND_PANEL

BLOCK = BlockConfig().block_size_px


def _blocks(image, surface_id, stride=BLOCK):
    """(mean blue, panel fraction) of every full 100 x 100 block (placed every ``stride`` px)."""
    out = []
    h, w = surface_id.shape
    for y in range(0, h - BLOCK + 1, stride):
        for x in range(0, w - BLOCK + 1, stride):
            blk = (slice(y, y + BLOCK), slice(x, x + BLOCK))
            out.append((image[blk][..., 2].mean(), ((surface_id[blk] >> 56) == KIND_PANEL).mean()))
    return np.array(out)


def test_ironbow_passes_the_block_rule_on_dense_arrays(dense_survey):
    stats = []
    for i in (0, 5):
        img = dense_survey.render(i)
        stats.append(_blocks(img.image, img.surface_id))
    stats = np.vstack(stats)
    panel_blocks = stats[stats[:, 1] > 0.75]
    assert len(panel_blocks) > 10
    # paper 2.1: mean B <= 64 is a PV block
    assert (panel_blocks[:, 0] <= 64).mean() > 0.95


def test_open_ground_is_blue_or_purple(utility_survey):
    img = utility_survey.render(1)
    ground = (img.surface_id >> 56) == 0
    assert ground.mean() > 0.3  # wide utility spacing shows the ground between the rows
    assert img.image[ground][:, 2].mean() > 90
    assert img.image[(img.surface_id >> 56) == KIND_PANEL][:, 2].mean() < 64
    # the block rule: blocks of open ground (shadows included) are not PV blocks
    stats = _blocks(img.image, img.surface_id, stride=20)
    open_ground = stats[stats[:, 1] < 0.05]
    assert len(open_ground) >= 3 and (open_ground[:, 0] > 64).all()


def test_ironbow_lut_runs_from_dark_blue_through_orange_to_white():
    lut = ironbow_lut().astype(int)
    assert lut.shape == (256, 3)
    assert lut[40, 2] > 100 and lut[40, 0] < 80  # cold: blue
    assert lut[190, 2] < 30 and lut[190, 0] > 240  # warm: orange / yellow, little blue
    assert (lut[255] > 220).all()  # hottest: white


@pytest.mark.parametrize('palette', ['whitehot', 'celsius', 'counts'])
def test_other_palettes_have_their_encoding(dense_survey, palette):
    r = Renderer(dense_survey.scene, dense_survey.intrinsics, RenderConfig(palette=palette), 1)
    img = r.render(dense_survey.true_poses[0], 0)
    assert img.encoding == PALETTE_ENCODINGS[palette]
    assert img.image.shape == (512, 640)
    if palette == 'celsius':
        assert img.image.dtype == np.float32
        pan = (img.surface_id >> 56) == KIND_PANEL
        # panels in the sun are far warmer than the ground (paper 2.1)
        assert np.median(img.image[pan]) > np.median(img.image[~pan]) + 10
    elif palette == 'counts':
        assert img.image.dtype == np.uint16
        assert 29000 < np.median(img.image) < 35000  # centikelvin around 20-70 deg C
    else:
        assert img.image.dtype == np.uint8 and img.jpeg is not None


def test_agc_changes_levels_between_neighbouring_images(dense_survey):
    r = dense_survey.renderer
    pose = dense_survey.true_poses[1]
    a, b = r.render(pose, 1), r.render(pose, 2)  # same view, the next image's gain and noise
    assert np.array_equal(a.temperature_c, b.temperature_c)
    assert abs(float(a.image.mean()) - float(b.image.mean())) > 0.5
    again = r.render(pose, 1)
    assert np.array_equal(a.image, again.image)  # seeded per image index


def test_column_fixed_pattern_noise_is_visible_on_a_uniform_scene(dense_survey):
    cfg = RenderConfig(palette='celsius', blur_sigma_px=0.0, temporal_noise_c=0.0,
                       vignetting_c=0.0, row_fpn_c=0.0)
    r = Renderer(dense_survey.scene, dense_survey.intrinsics, cfg, 5)
    img = r.render(dense_survey.true_poses[0], 0)
    residual = img.image - img.temperature_c
    cols = residual.mean(axis=0)
    assert 0.05 < cols.std() < 0.4
    assert np.allclose(residual, cols[None, :], atol=1e-4)
