"""deviloc_jax.pixels: the two pixel conventions, resized <-> original pixels, the resize routine.
(The long-side rule and resize_long_side: tests/test_io.py.)"""
import jax.numpy as jnp
import numpy as np

from deviloc_jax import pixels


def test_colmap_shift_both_ways_keeps_dtype():
    xy = np.array([[0.0, 0.0], [639.0, 479.0]], np.float32)
    np.testing.assert_array_equal(pixels.to_colmap(xy), [[0.5, 0.5], [639.5, 479.5]])
    assert pixels.to_colmap(xy).dtype == np.float32 and pixels.from_colmap(xy).dtype == np.float32
    np.testing.assert_array_equal(pixels.from_colmap(pixels.to_colmap(xy)), xy)
    assert pixels.to_colmap(jnp.zeros((1, 2), jnp.float32)).dtype == jnp.float32     # JAX arrays too


def test_resized_pixels_keep_the_image_edges():
    scale = np.array([2.0, 4.0], np.float32)           # original / resized, x then y
    # the resized image's top-left corner (-0.5, -0.5) stays the original's; its centre 0 is 1 px right of it
    np.testing.assert_array_equal(pixels.to_original(np.array([[-0.5, -0.5], [0.0, 0.0]]), scale),
                                  [[-0.5, -0.5], [0.5, 1.5]])
    xy = np.array([[3.25, 7.0], [0.0, 100.5]])
    np.testing.assert_allclose(pixels.to_resized(pixels.to_original(xy, scale), scale), xy, atol=1e-12)
    np.testing.assert_array_equal(pixels.to_resized(np.array([[0.5, 1.5]]), scale), [[0.0, 0.0]])


def test_resize_to_a_size_and_back_to_its_own():
    img = np.arange(40 * 60, dtype=np.uint8).reshape(40, 60)
    same, scale = pixels.resize(img, (40, 60))
    assert same is img and scale.dtype == np.float32 and list(scale) == [1.0, 1.0]
    small, scale = pixels.resize(img, (20, 20))
    assert small.shape == (20, 20) and list(scale) == [3.0, 2.0]
