"""The cameras frame the work: measured through each camera's own intrinsic and extrinsic matrices
over 50 seeded resets (the paper's camera and bin noise): the bins fill at least 80 % of the image
side in every view, and a 5 cm block spans at least 4 pixels at 64x64 (median at least 5) and at
least 8 pixels at 128x128. Before the cameras were re-aimed a block spanned 2.4 to 3.4 pixels."""

import numpy as np
import pytest

from mv_maniskill.framing import framing_over_seeds

SEEDS = range(50)


@pytest.mark.heavy
@pytest.mark.parametrize("resolution,min_px", [(64, 4.0), (128, 8.0)])
def test_bins_fill_the_views_and_blocks_are_big_enough(resolution, min_px):
    stats = framing_over_seeds("MVStackLarge-v1", SEEDS, resolution)
    assert set(stats) == {"shoulder", "left", "right"}
    for cam, s in stats.items():
        assert len(s["block_px"]) == 2 * len(SEEDS)
        assert s["bins_span"].min() >= 0.8, f"{cam}: bins span only {s['bins_span'].min():.2f} of the image"
        assert s["bins_span"].max() <= 1.0
        assert s["block_px"].min() >= min_px, f"{cam}: a block spans {s['block_px'].min():.1f} px"
        assert np.median(s["block_px"]) >= 1.25 * min_px
