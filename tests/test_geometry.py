"""Camera geometry and feature sampling against independent numpy references."""
import numpy as np


def test_bilinear_sample_matches_numpy_at_every_border():
    from deviloc_jax.geometry import bilinear_sample

    rng = np.random.default_rng(0)
    H, W, C = 5, 7, 3
    fmap = rng.normal(size=(H, W, C)).astype(np.float32)

    def ref(x, y):                       # zero padding, corners at pixel centres (align_corners=True)
        out = np.zeros(C)
        for xi in (np.floor(x), np.floor(x) + 1):
            for yi in (np.floor(y), np.floor(y) + 1):
                w = (1 - abs(x - xi)) * (1 - abs(y - yi))
                if 0 <= xi <= W - 1 and 0 <= yi <= H - 1:
                    out += w * fmap[int(yi), int(xi)]
        return out

    xy = np.array([[0, 0], [W - 1, H - 1], [W - 1, 0], [0, H - 1], [W - 1.0, 2.3], [W - 1.5, H - 1.25],
                   [-0.5, 1.0], [W - 0.5, 1.0], [3.2, -0.7], [2.0, H - 0.4], [W, H], [-1, -1], [2.5, 1.5]],
                  np.float32)
    got = np.asarray(bilinear_sample(fmap, xy))
    want = np.stack([ref(float(x), float(y)) for x, y in xy])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got[1], fmap[H - 1, W - 1], rtol=1e-6)     # the last column and row are read
