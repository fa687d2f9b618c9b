"""Image features: edge maps, ignore masks, distance maps, bilinear sampling, pyramids."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from recon import features as F

# --------------------------------------------------------------------------------------
# synthetic images
# --------------------------------------------------------------------------------------

DISC_CENTRE = (63.3, 60.7)  # (col, row)
DISC_RADIUS = 30.0


def _disc_image(shape=(128, 128), centre=DISC_CENTRE, radius=DISC_RADIUS, dark=80.0, bg=170.0,
                noise=6.0, seed=0, supersample=4) -> np.ndarray:
    """A dark anti-aliased disc on a noisy background, float in 8-bit units."""
    h, w = shape
    s = supersample
    off = (np.arange(s) + 0.5) / s - 0.5
    rr = (np.arange(h)[:, None] + off[None, :]).reshape(-1)
    cc = (np.arange(w)[:, None] + off[None, :]).reshape(-1)
    inside = (cc[None, :] - centre[0]) ** 2 + (rr[:, None] - centre[1]) ** 2 <= radius ** 2
    cover = inside.reshape(h, s, w, s).mean(axis=(1, 3))
    img = bg + (dark - bg) * cover
    img += np.random.default_rng(seed).normal(0.0, noise, shape)
    return np.clip(img, 0, 255)


def _as_uint8(img255):
    return np.rint(img255).astype(np.uint8)


def _radial_error(edges, centre=DISC_CENTRE, radius=DISC_RADIUS):
    r, c = np.nonzero(edges)
    return np.abs(np.hypot(c - centre[0], r - centre[1]) - radius)


def _true_circle_points(n=360, centre=DISC_CENTRE, radius=DISC_RADIUS):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t)], axis=1)


def _has_2x2_block(e):
    return bool((e[:-1, :-1] & e[1:, :-1] & e[:-1, 1:] & e[1:, 1:]).any())


DETECTORS = {
    "gaussian": lambda img, **kw: F.gaussian_canny(img, **kw),
    "bilateral": lambda img, **kw: F.bilateral_canny(img, **kw),
    "bank": lambda img, **kw: F.canny_bank(img, **kw),
    "bank_multisigma": lambda img, **kw: F.canny_bank(img, sigma_px=(1.0, 1.5, 2.0), min_votes=2, **kw),
}


# --------------------------------------------------------------------------------------
# normalise_image
# --------------------------------------------------------------------------------------

def test_normalise_image_dtypes_and_ranges():
    u8 = np.array([[0, 51, 255]], np.uint8)
    np.testing.assert_allclose(F.normalise_image(u8), [[0, 0.2, 1]], atol=1e-7)
    u16 = np.array([[0, 13107, 65535]], np.uint16)
    np.testing.assert_allclose(F.normalise_image(u16), [[0, 0.2, 1]], atol=1e-7)
    np.testing.assert_allclose(F.normalise_image(u16, in_range=(0, 4095)), [[0, 1, 1]])
    f = np.array([[-0.5, 0.25, 2.0, np.nan, np.inf]])
    out = F.normalise_image(f)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [[0, 0.25, 1, 0, 0]])
    np.testing.assert_allclose(F.normalise_image(np.array([[True, False]])), [[1, 0]])
    assert not F.normalise_image(np.full((3, 3), 7, np.uint8), in_range=(5, 5)).any()


def test_normalise_image_robust_percentiles_ignore_masked_pixels():
    img = np.linspace(0, 1000, 101 * 3).reshape(3, 101)
    out = F.normalise_image(img, percentiles=(10, 90))
    lo, hi = np.percentile(img, (10, 90))
    np.testing.assert_allclose(out, np.clip((img - lo) / (hi - lo), 0, 1), atol=1e-6)
    ignore = img > 500
    out = F.normalise_image(img, percentiles=(0, 100), ignore_mask=ignore)
    assert out[~ignore].min() == 0.0 and out[~ignore].max() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        F.normalise_image(img, percentiles=(1, 99), in_range=(0, 1))
    with pytest.raises(ValueError):
        F.normalise_image(np.zeros((2, 2, 3)))


# --------------------------------------------------------------------------------------
# edge detectors on a synthetic disc
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(DETECTORS))
def test_edges_of_a_dark_disc_lie_on_its_boundary(name):
    img = _as_uint8(_disc_image())
    edges = DETECTORS[name](img)
    assert edges.dtype == bool and edges.shape == img.shape
    err = _radial_error(edges)
    assert err.size > 150
    assert err.max() <= 1.0, err.max()
    # and the whole boundary is found: every true boundary point within 1 px of an edge
    d = F.sample_map(F.edge_distance_map(edges), _true_circle_points())
    assert d.max() <= 1.0, d.max()


def test_thresholds_mean_the_same_for_8_bit_16_bit_and_float_images():
    img8 = _as_uint8(_disc_image(noise=10.0))
    e8 = F.gaussian_canny(img8)
    e16 = F.gaussian_canny(img8.astype(np.uint16) * 257)
    ef = F.gaussian_canny(img8 / 255.0)
    assert np.array_equal(e8, e16)
    assert (e8 ^ ef).sum() <= 2  # float64 -> float32 rounding at the hysteresis limits


def test_canny_thresholds_are_in_8_bit_gradient_units():
    # a ramp of slope s per pixel has 3x3-Sobel magnitude 8 s (|gx| + |gy|); a step in
    # slope at the middle column makes a single edge line where the gradient peaks
    x = np.arange(64, dtype=float)
    for slope, expect_edges in ((3.0, True), (2.0, False)):  # Sobel 24 vs threshold 20/22
        col_profile = np.where(x < 32, 100.0, 100.0 + slope * (x - 32))
        col_profile = np.where(x > 40, col_profile[40], col_profile)
        img = np.tile(col_profile / 255.0, (32, 1))
        edges = F.gaussian_canny(img, sigma_px=0, low=20.0, high=22.0)
        assert edges[:, 5:59].any() == expect_edges


def test_canny_bank_output_is_thin_and_small_components_are_removed():
    rng = np.random.default_rng(3)
    img = _disc_image(noise=6.0, seed=3)
    img[10:12, 100:103] = 20.0  # a tiny dark speck: a short closed edge loop
    img = _as_uint8(img)
    bank = dict(sigma_px=(1.0, 1.5, 2.0, 2.5), thresholds=((15, 45), (30, 90)))
    edges = F.canny_bank(img, min_length_px=0, **bank)
    assert not _has_2x2_block(edges)
    assert edges[8:15, 97:106].any()
    edges = F.canny_bank(img, min_length_px=20, **bank)
    assert not edges[8:15, 97:106].any()
    assert _radial_error(edges).size > 150
    # thinning a random thick pattern never leaves a 2x2 block and keeps it non-empty
    blob = rng.random((60, 60)) < 0.6
    t = F.thin_edges(blob)
    assert t.any() and not _has_2x2_block(t) and not (t & ~blob).any()


def test_min_votes_keeps_only_edges_several_detectors_agree_on():
    img = _disc_image(noise=0.0)
    img[:, :20] += np.where(np.arange(img.shape[1])[:20] % 8 < 4, 6.0, 0.0)  # weak stripes
    img = _as_uint8(img)
    weak_and_strong = dict(thresholds=((5, 15), (30, 90), (45, 135)), sigma_px=1.0, min_length_px=0)
    one = F.canny_bank(img, min_votes=1, **weak_and_strong)
    two = F.canny_bank(img, min_votes=2, **weak_and_strong)
    assert one[:, :16].sum() > 50
    assert two[:, :16].sum() == 0
    assert _radial_error(two).size > 150 and _radial_error(two).max() <= 1.0
    with pytest.raises(ValueError):
        F.canny_bank(img, min_votes=4, **weak_and_strong)


def test_keep_near_dark_drops_edges_of_objects_that_are_not_metal():
    img = _disc_image(noise=3.0)
    rr, cc = np.mgrid[:128, :128]
    img[(rr > 100) & (rr < 120) & (cc > 20) & (cc < 100)] = 230.0  # a bright, non-metal bar
    img = _as_uint8(img)
    every = F.gaussian_canny(img)
    metal = F.gaussian_canny(img, keep_near_dark=True)
    bar_zone = (rr > 96) & (rr < 124)
    assert (every & bar_zone).sum() > 100
    assert not (metal & bar_zone).any()
    assert np.array_equal(metal & ~bar_zone, every & ~bar_zone)  # the disc keeps all its edges
    # a threshold below the disc's intensity (80) removes everything
    assert not F.gaussian_canny(img, keep_near_dark=dict(threshold=60, radius_px=3)).any()
    with pytest.raises(ValueError):
        F.gaussian_canny(img, keep_near_dark=dict(treshold=60))
    dark = F.dark_metal_mask(img)
    assert dark[int(DISC_CENTRE[1]), int(DISC_CENTRE[0])] and not dark[110, 60] and not dark[5, 5]


# --------------------------------------------------------------------------------------
# ignore masks
# --------------------------------------------------------------------------------------

def test_polygon_mask_covers_pixel_centres_inside_and_overlaps_do_not_cancel():
    square = np.array([[2.0, 3.0], [6.0, 3.0], [6.0, 8.0], [2.0, 8.0]])  # (col, row)
    m = F.ignore_mask_from_polygons((12, 10), [square])
    expect = np.zeros((12, 10), bool)
    expect[3:9, 2:7] = True
    assert np.array_equal(m, expect)
    both = F.ignore_mask_from_polygons((12, 10), [square, square + [1.0, 1.0]])
    assert both[5, 4] and both[9, 7] and both.sum() == 30 + 30 - 20  # 5x6 each, 4x5 overlap


@pytest.mark.parametrize("name", sorted(DETECTORS))
def test_every_detector_honours_the_ignore_mask(name):
    img = _as_uint8(_disc_image())
    left_half = np.array([[-1, -1], [DISC_CENTRE[0], -1], [DISC_CENTRE[0], 130], [-1, 130]])
    ignore = F.ignore_mask_from_polygons(img.shape, [left_half]) | F.ignore_border(img.shape, 4)
    full = DETECTORS[name](img)
    part = DETECTORS[name](img, ignore_mask=ignore)
    assert not (part & ignore).any()
    assert (part & ~ignore).sum() >= 0.9 * (full & ~ignore).sum()
    assert part.sum() > 60


def test_ignore_border_and_apply_ignore_mask():
    b = F.ignore_border((6, 7), 2)
    assert b.sum() == 6 * 7 - 2 * 3 and not b[2:4, 2:5].any()
    assert not F.ignore_border((6, 7), 0).any()
    e = np.ones((6, 7), bool)
    assert np.array_equal(F.apply_ignore_mask(e, b), ~b)
    assert np.array_equal(F.apply_ignore_mask(e, None), e)
    with pytest.raises(ValueError):
        F.apply_ignore_mask(e, np.zeros((6, 6), bool))


def test_ignore_collimation_masks_the_letterbox_and_its_edge():
    img = _disc_image(shape=(160, 128), centre=(63.3, 80.7), noise=2.0)
    img[:20] = 0.0
    img[140:] = 0.0
    img = _as_uint8(img)
    ign = F.ignore_collimation(img, margin_px=5)
    assert ign[:25].all() and ign[136:].all() and not ign[26:134].any()
    edges = F.gaussian_canny(img)
    assert edges[15:25].any()  # the bar boundary is a strong edge ...
    masked = F.gaussian_canny(img, ignore_mask=ign)
    assert not masked[:26].any() and not masked[135:].any()  # ... gone when masked
    err = _radial_error(masked, centre=(63.3, 80.7))
    assert err.size > 150 and err.max() <= 1.0
    # a dark object inside the field is not collimation
    img2 = img.copy()
    img2[60:70, 60:70] = 0
    assert np.array_equal(F.ignore_collimation(img2, margin_px=5), ign)


# --------------------------------------------------------------------------------------
# distance maps
# --------------------------------------------------------------------------------------

def test_distance_map_matches_analytic_distances():
    e = np.zeros((40, 50), bool)
    e[12, 30] = True
    d = F.edge_distance_map(e)
    rr, cc = np.mgrid[:40, :50]
    np.testing.assert_allclose(d, np.hypot(rr - 12, cc - 30), atol=1e-4)
    line = np.zeros((40, 50), bool)
    line[:, 10] = True
    d = F.edge_distance_map(line, truncate_px=15.0)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, np.minimum(np.abs(cc - 10), 15.0), atol=1e-5)
    # a disc's boundary: at a pixel inside, the distance is R - |p - centre| (edges within 1 px)
    edges = F.gaussian_canny(_as_uint8(_disc_image(noise=0.0)))
    dd = F.edge_distance_map(edges)
    r2, c2 = np.mgrid[:128, :128]
    rho = np.hypot(c2 - DISC_CENTRE[0], r2 - DISC_CENTRE[1])
    test = (rho < DISC_RADIUS - 3) | ((rho > DISC_RADIUS + 3) & (rho < DISC_RADIUS + 25))
    np.testing.assert_allclose(dd[test], np.abs(DISC_RADIUS - rho[test]), atol=1.0)


@pytest.mark.parametrize("method", ["exact", "opencv"])
def test_distance_map_methods_agree_with_scipy(method):
    rng = np.random.default_rng(11)
    for shape, density in (((1, 1), 1.0), ((1, 9), 0.3), ((33, 1), 0.1), ((50, 70), 0.003), ((64, 48), 0.2)):
        e = rng.random(shape) < density
        e.flat[rng.integers(e.size)] = True
        d = F.edge_distance_map(e, method=method)
        np.testing.assert_allclose(d, ndimage.distance_transform_edt(~e), atol=2e-5)
    with pytest.raises(ValueError):
        F.edge_distance_map(e, method="chamfer")


def test_distance_map_without_edges():
    assert np.isinf(F.edge_distance_map(np.zeros((4, 5), bool))).all()
    assert (F.edge_distance_map(np.zeros((4, 5), bool), truncate_px=7) == 7).all()
    d, n = F.edge_distance_and_nearest(np.zeros((4, 5), bool))
    assert np.isinf(d).all() and (n == -1).all()


@pytest.mark.parametrize("method", ["exact", "opencv"])
def test_nearest_edge_pixel_is_an_edge_at_the_reported_distance(method):
    rng = np.random.default_rng(7)
    for density in (0.002, 0.02, 0.3):
        e = rng.random((47, 61)) < density
        e[3, 5] = True
        d, n = F.edge_distance_and_nearest(e, method=method)
        assert d.dtype == np.float32 and n.dtype == np.int32 and n.shape == e.shape + (2,)
        assert e[n[..., 0], n[..., 1]].all()
        rr, cc = np.mgrid[:47, :61]
        np.testing.assert_allclose(d, np.hypot(n[..., 0] - rr, n[..., 1] - cc), atol=1e-5)
        exact = ndimage.distance_transform_edt(~e)
        if method == "exact":
            np.testing.assert_allclose(d, exact, atol=1e-5)
            np.testing.assert_allclose(d, F.edge_distance_map(e), atol=1e-4)
        else:  # chamfer labels: exact close to edges
            near = exact <= 5
            np.testing.assert_allclose(d[near], exact[near], atol=1e-5)


def test_nearest_edge_coordinates_on_a_known_layout():
    e = np.zeros((20, 30), bool)
    e[2, 3] = e[15, 25] = True
    d, n = F.edge_distance_and_nearest(e, truncate_px=10.0)
    assert tuple(n[0, 0]) == (2, 3) and tuple(n[19, 29]) == (15, 25)
    assert tuple(n[8, 13]) == (2, 3)  # (6, 10) away vs (7, 12)
    assert d[0, 0] == pytest.approx(np.hypot(2, 3))
    assert d[8, 13] == pytest.approx(min(np.hypot(6, 10), 10.0))
    assert d.max() == pytest.approx(10.0)


# --------------------------------------------------------------------------------------
# bilinear sampling
# --------------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(
    h=st.integers(2, 40), w=st.integers(2, 40),
    a=st.floats(-100, 100), b=st.floats(-10, 10), c=st.floats(-10, 10),
    u=st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=1, max_size=30),
    as32=st.booleans(),
)
def test_bilinear_sampling_is_exact_for_linear_ramps(h, w, a, b, c, u, as32):
    rr, cc = np.mgrid[:h, :w]
    ramp = a + b * cc + c * rr
    m = ramp.astype(np.float32) if as32 else ramp
    pts = np.array(u) * [w - 1, h - 1]  # (col, row) anywhere in the valid rectangle
    vals, grad = F.sample_map(m, pts, return_gradient=True)
    tol = 1e-3 if as32 else 1e-9
    np.testing.assert_allclose(vals, a + b * pts[:, 0] + c * pts[:, 1], atol=tol * (1 + abs(a)))
    np.testing.assert_allclose(grad, np.broadcast_to([b, c], grad.shape), atol=tol * 10)


def test_sample_map_integer_points_outside_points_and_shapes():
    m = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert F.sample_map(m, [[1, 2]])[0] == m[2, 1]
    assert F.sample_map(m, [[3, 2]])[0] == m[2, 3]  # the far corner is inside
    out = F.sample_map(m, [[-0.01, 1], [3.01, 1], [1, 2.5], [np.nan, 1]], outside=99.0)
    assert list(out[:3]) == [99.0, 99.0, 99.0] and np.isnan(out[3])
    assert np.isnan(F.sample_map(m, [[-1.0, 0.0]])[0])  # default outside is NaN
    clamped = F.sample_map(m, [[-5.0, 0.0], [10.0, 10.0]], outside=None)
    np.testing.assert_allclose(clamped, [m[0, 0], m[2, 3]])
    grid = np.zeros((5, 7, 2))
    assert F.sample_map(m, grid).shape == (5, 7)
    assert F.sample_map(m, np.array([1.5, 0.5])).shape == ()
    with pytest.raises(ValueError):
        F.sample_map(m, np.zeros((4, 3)))
    one_px = np.array([[4.0]])
    assert F.sample_map(one_px, [[0.0, 0.0]])[0] == 4.0


def test_sample_map_gradient_matches_finite_differences_on_a_distance_map():
    edges = F.gaussian_canny(_as_uint8(_disc_image()))
    d = F.edge_distance_map(edges, truncate_px=20)
    rng = np.random.default_rng(1)
    pts = rng.uniform(10, 110, (200, 2)) + 0.37
    _, g = F.sample_map(d, pts, return_gradient=True)
    h = 1e-4
    gx = (F.sample_map(d, pts + [h, 0]) - F.sample_map(d, pts - [h, 0])) / (2 * h)
    gy = (F.sample_map(d, pts + [0, h]) - F.sample_map(d, pts - [0, h])) / (2 * h)
    np.testing.assert_allclose(g, np.stack([gx, gy], 1), atol=1e-3)


# --------------------------------------------------------------------------------------
# pyramids
# --------------------------------------------------------------------------------------

def _blob(shape, centre, sigma=6.0):
    rr, cc = np.mgrid[:shape[0], :shape[1]]
    return np.exp(-((cc - centre[0]) ** 2 + (rr - centre[1]) ** 2) / (2 * sigma ** 2)).astype(np.float32)


def _centroid(a):
    rr, cc = np.mgrid[:a.shape[0], :a.shape[1]]
    return np.array([(a * cc).sum(), (a * rr).sum()]) / a.sum()


@pytest.mark.parametrize("method", ["gaussian", "area"])
def test_pyramid_pixel_coordinate_mapping(method):
    centre = np.array([101.3, 87.6])
    levels = F.image_pyramid(_blob((201, 243), centre), 4, method=method)
    assert len(levels) == 4
    for l, img in enumerate(levels):
        np.testing.assert_allclose(_centroid(img), F.pyramid_points(centre, 0, l, method=method), atol=0.02)
    if method == "gaussian":
        assert [a.shape for a in levels] == [(201, 243), (101, 122), (51, 61), (26, 31)]
        np.testing.assert_allclose(F.pyramid_points(centre, 0, 2), centre / 4)
    else:
        assert [a.shape for a in levels] == [(201, 243), (100, 121), (50, 60), (25, 30)]
        np.testing.assert_allclose(F.pyramid_points(centre, 0, 2, method="area"), (centre + 0.5) / 4 - 0.5)
    back = F.pyramid_points(F.pyramid_points(centre, 0, 3, method=method), 3, 0, method=method)
    np.testing.assert_allclose(back, centre)


def test_pyramid_keeps_dtype_and_level_zero():
    img = _as_uint8(_disc_image())
    levels = F.image_pyramid(img, 3)
    assert levels[0] is img or np.array_equal(levels[0], img)
    assert all(a.dtype == np.uint8 for a in levels)
    assert F.image_pyramid(img, 2, method="area")[1].dtype == np.uint8
    with pytest.raises(ValueError):
        F.image_pyramid(img, 0)


# --------------------------------------------------------------------------------------
# real fluoroscopy
# --------------------------------------------------------------------------------------

def _mask_boundary(mask):
    return mask & ~ndimage.binary_erosion(mask, structure=np.ones((3, 3)), border_value=0)


@pytest.mark.realdata
def test_gaussian_canny_recipe_finds_the_implant_outlines_in_real_fluoroscopy(shared_data):
    import cv2

    folder = shared_data / "jointtrack-kneel1"
    image_path = folder / "images" / "AT_K1_V1_0160.tif"
    if not image_path.is_file():
        pytest.skip(f"{image_path} not found")
    img = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (1024, 1024) and img.dtype == np.uint8
    masks = {}
    for part in ("fem", "tib"):
        m = cv2.imread(str(folder / "labels" / f"AT_K1_V1_0160_label_{part}.tif"), cv2.IMREAD_UNCHANGED)
        masks[part] = m > 0

    # metal is dark: the implants are darker than the bone and soft tissue around them
    ring = (F.edge_distance_map(masks["fem"]) > 5) & (F.edge_distance_map(masks["fem"]) <= 30)
    ring &= ~masks["tib"]
    assert np.median(img[masks["fem"]]) < np.median(img[ring]) - 50

    ignore = F.ignore_collimation(img) | F.ignore_border(img.shape, 8)
    assert ignore[:110].all() and ignore[915:].all() and not ignore[130:890, 20:1000].any()
    edges = F.gaussian_canny(img, 1.5, 30, 90, keep_near_dark=True, ignore_mask=ignore)
    dist = F.edge_distance_map(edges)
    # measured: femoral 86 %, tibial 89 % of the label boundary within 2 px
    for part, minimum in (("fem", 0.80), ("tib", 0.83)):
        boundary = _mask_boundary(masks[part])
        assert (dist[boundary] <= 2.0).mean() >= minimum, part
        # control: the same outline displaced by 8 px mostly misses the edges
        shifted = np.roll(boundary, (8, 8), axis=(0, 1))
        assert (dist[shifted] <= 2.0).mean() < 0.5, part
