"""gnss_io.vec3 gives numpy's bits: the smoother's results stay byte-identical with it."""

import numpy as np

from gnss_io.vec3 import cross3, cross_rows, dot3, norm3


def _vectors(shape, seed):
    # ECEF-sized positions, metre-sized differences and tiny values: rounding at every scale,
    # with the special values a real epoch can hold
    rng = np.random.default_rng(seed)
    x = rng.normal(size=shape) * 10.0 ** rng.integers(-6, 8, size=shape)
    x.flat[:6] = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-310]
    return x


@np.errstate(invalid="ignore")  # inf * 0 in the special values, as in numpy's own product
def test_norm3_is_numpys_norm_bit_for_bit():
    for shape in ((1000, 3), (40, 30, 3)):
        x = _vectors(shape, 1)
        np.testing.assert_array_equal(norm3(x), np.linalg.norm(x, axis=-1))
        np.testing.assert_array_equal(norm3(x[::2]), np.linalg.norm(x[::2], axis=-1))  # a strided view


@np.errstate(invalid="ignore")
def test_dot3_is_numpys_sum_of_products_bit_for_bit():
    a, b = _vectors((1000, 3), 2), _vectors((1000, 3), 3)
    np.testing.assert_array_equal(dot3(a, b), np.sum(a * b, axis=1))
    np.testing.assert_array_equal(dot3(a, b[0]), np.sum(a * b[0], axis=1))  # one vector against rows


@np.errstate(invalid="ignore")
def test_cross_products_are_numpys_bit_for_bit():
    a, b = _vectors((1000, 3), 4), _vectors((1000, 3), 5)
    np.testing.assert_array_equal(cross_rows(a, b[7]), np.cross(a, b[7]))
    np.testing.assert_array_equal(cross3(a[9], b[7]), np.cross(a[9], b[7]))
