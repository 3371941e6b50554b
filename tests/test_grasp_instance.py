"""Family 1 (paper 000 eqs. 2-4, Algorithm 2): every score term on hand-computed inputs."""

import numpy as np
import pytest

from binpick_cli.formats import object_model
from binpick_cli.geometry import rotations
from binpick_cli.grasp import instance

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
DIST = np.zeros(5)
SHAPE = (480, 640)
P = instance.InstanceParams()


@pytest.fixture(scope="module")
def pack():
    return object_model.load("usb_pack")


def pose(z=0.5, yaw_deg=0.0):
    T = np.eye(4)
    T[:3, :3] = rotations.matrix_from_axis_angle([0, 0, 1], np.radians(yaw_deg)) if yaw_deg else np.eye(3)
    T[:3, 3] = [0.0, 0.0, z]
    return T


def whole(pack, T):
    E, (r0, c0) = instance.silhouette(pack, T, K, DIST)
    mask = np.zeros(SHAPE, bool)
    rows, cols = np.nonzero(E)
    rows, cols = rows + r0, cols + c0
    keep = (rows >= 0) & (rows < SHAPE[0]) & (cols >= 0) & (cols < SHAPE[1])
    mask[rows[keep], cols[keep]] = True
    kp = instance.project(K, DIST, T, pack.classes[0].keypoints_obj)
    return mask, kp


def test_a_whole_unoccluded_part_scores_one(pack):
    T = pose(yaw_deg=20)
    mask, kp = whole(pack, T)
    s = instance.scores(mask, kp, np.ones(4), np.ones(4, bool), pack, 0, T, K, DIST, P)
    for k in ("S_area", "S_compact", "S_mask", "S_vis", "S_inside", "S_geo", "S_conf", "S_kpt", "S"):
        assert s[k] == pytest.approx(1.0, abs=1e-9), k
    assert instance.decide(s, P) == (None, {})
    # the silhouette of a 100 x 60 mm face at 0.5 m with f = 600 px: 120 x 72 px
    assert s["expected_area_px"] == pytest.approx(120 * 72, rel=0.03)


def test_hand_computed_keypoint_terms(pack):
    T = pose()
    mask, kp = whole(pack, T)
    conf = np.array([1.0, 0.9, 0.6, 0.2])
    vis = conf >= P.keypoint_min_conf
    kp = kp.copy()
    kp[3] += [-40.0, 0.0]  # keypoint 4 (the left corner) moved 40 px further left: off the mask and the model
    s = instance.scores(mask, kp, conf, vis, pack, 0, T, K, DIST, P)
    assert s["S_vis"] == pytest.approx(0.75)
    assert s["S_inside"] == pytest.approx(0.75)
    assert s["S_conf"] == pytest.approx((1.0 + 0.9 + 0.6 + 0.2) / 4)
    # OKS of the moved keypoint: exp(-d^2 / (2 |E| (2 sigma)^2)), sigma 0.05, the others exact
    oks = np.exp(-40.0 ** 2 / (2 * s["expected_area_px"] * (2 * 0.05) ** 2))
    assert s["S_geo"] == pytest.approx((3 + oks) / 4, abs=1e-9)
    expect_kpt = 0.25 * (s["S_vis"] + s["S_inside"] + s["S_geo"] + s["S_conf"])
    assert s["S_kpt"] == pytest.approx(expect_kpt)
    assert s["S"] == pytest.approx(0.5 * s["S_mask"] + 0.5 * expect_kpt)
    assert instance.decide(s, P)[0] == "keypoint_score_below_threshold"


def test_occlusion_lowers_area_and_compactness(pack):
    T = pose()
    mask, kp = whole(pack, T)
    rows, cols = np.nonzero(mask)
    cut = mask.copy()
    cut[:, cols.min() + (cols.max() - cols.min() + 1) // 2:] = False  # the right half hidden: still a rectangle
    s = instance.scores(cut, kp, np.ones(4), np.ones(4, bool), pack, 0, T, K, DIST, P)
    assert s["S_area"] == pytest.approx(0.5, abs=0.01)
    assert s["S_compact"] == pytest.approx(1.0, abs=0.02)
    assert s["S_mask"] == pytest.approx(0.75, abs=0.01)
    assert instance.decide(s, P) == ("mask_score_below_threshold", {"S_mask": s["S_mask"], "tau_mask": 0.91})
    # a bite out of a corner: the rectangle stays, the fill drops
    bite = mask.copy()
    bite[rows.min():rows.min() + 30, cols.min():cols.min() + 40] = False
    s = instance.scores(bite, kp, np.ones(4), np.ones(4, bool), pack, 0, T, K, DIST, P)
    lost = 1 - bite.sum() / mask.sum()
    assert s["S_area"] == pytest.approx(1 - lost, abs=1e-6)
    assert s["S_compact"] == pytest.approx(1 - lost, abs=0.02)


def test_thresholds_are_inclusive_and_parameters():
    base = {"S_mask": 0.91, "S_kpt": 0.94, "S": 0.925}
    assert instance.decide(base, P) == (None, {})
    assert instance.decide({**base, "S_mask": 0.9099}, P)[0] == "mask_score_below_threshold"
    assert instance.decide({**base, "S_kpt": 0.9399}, P)[0] == "keypoint_score_below_threshold"
    assert instance.decide({**base, "S": 0.9199}, P)[0] == "score_below_threshold"
    loose = instance.InstanceParams(tau_mask=0.5, tau_kpt=0.5, tau_score=0.5)
    assert instance.decide({"S_mask": 0.6, "S_kpt": 0.6, "S": 0.6}, loose) == (None, {})
    with pytest.raises(ValueError, match="tau_mask"):
        instance.InstanceParams(tau_mask=1.5)


def test_part_cut_by_the_image_border_loses_area(pack):
    T = pose()
    T[0, 3] = 0.27  # 0.27 m right at 0.5 m: the centre 324 px right of the principal point, half outside
    mask, kp = whole(pack, T)
    s = instance.scores(mask, kp, np.ones(4), np.ones(4, bool), pack, 0, T, K, DIST, P)
    assert 0.3 < s["S_area"] < 0.7


def test_top_face_frame(pack):
    T = pose(yaw_deg=30)
    frames = instance.top_face_frames(pack, T)
    assert len(frames) == 2
    F = frames[0]
    np.testing.assert_allclose(F[:3, 2], [0, 0, 1], atol=1e-12)  # approach into the face
    np.testing.assert_allclose(F[:3, 3], [0, 0, 0.5 - 0.005], atol=1e-12)  # the top face's centre
    # the first closes across the 60 mm side (object y), the second across the 100 mm side
    assert abs(F[:3, 0] @ T[:3, 1]) == pytest.approx(1.0)
    assert abs(frames[1][:3, 0] @ T[:3, 0]) == pytest.approx(1.0)
    for G in frames:
        np.testing.assert_allclose(G[:3, :3] @ G[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(G[:3, :3]) == pytest.approx(1.0)
    # the pack turned over: its -z face looks at the camera
    flip = T.copy()
    flip[:3, :3] = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    F = instance.top_face_frames(pack, flip)[0]
    np.testing.assert_allclose(F[:3, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(F[:3, 3], [0, 0, 0.495], atol=1e-12)


def _centres_in_triangles(tri, h, w):
    """(h,w) bool by brute force: pixel centres (x = col, y = row) inside or on some triangle (T,3,2)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.zeros((h, w), bool)
    for a, b, c in tri:
        def side(p, q):
            return (q[0] - p[0]) * (y - p[1]) - (q[1] - p[1]) * (x - p[0])
        s1, s2, s3 = side(a, b), side(b, c), side(c, a)
        if abs((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])) == 0:
            continue
        out |= ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))
    return out


def test_fill_triangles_is_the_pixels_whose_centres_a_triangle_covers(pack):
    """Against a brute-force point-in-triangle test of every pixel centre, for random poses (edge
    ties aside: a centre within 1e-9 px of an edge may fall either way)."""
    from binpick_cli.geometry import raster

    rng = np.random.default_rng(3)
    for _ in range(12):
        T = np.eye(4)
        T[:3, :3] = rotations.matrix_from_axis_angle(rng.normal(size=3), rng.uniform(0, np.pi))
        T[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.9)]
        uv = instance.project(K, DIST, T, pack.vertices_m)
        # over instance.silhouette's box (the bounding box of the vertices, a pixel wider)
        S, (r0, c0) = instance.silhouette(pack, T, K, DIST)
        E = raster.fill_triangles((uv - [c0, r0])[pack.faces], *S.shape)
        assert np.array_equal(E, _centres_in_triangles((uv - [c0, r0])[pack.faces], *E.shape))
        assert not (E[0].any() or E[-1].any() or E[:, 0].any() or E[:, -1].any())
        # the cv2 rule of instance.silhouette holds every one of them, and a thin band more
        assert not (E & ~S).any()
        assert 0 < (S & ~E).sum() < 0.05 * E.sum()


def test_fill_triangles_area_counts_the_centres_inside_the_outline(pack):
    """A face-on pack: its outline is its near (top) face, a rectangle of 100 x 60 mm at 0.495 m;
    the exact silhouette holds exactly the pixel centres inside it."""
    T = pose()
    T[:3, 3] = [0.0013, -0.0007, 0.5]
    from binpick_cli.geometry import raster

    uv = instance.project(K, DIST, T, pack.vertices_m)
    E = raster.fill_triangles(uv[pack.faces], *SHAPE)
    u = 319.5 + 600.0 * (np.array([-0.05, 0.05]) + T[0, 3]) / 0.495
    v = 239.5 + 600.0 * (np.array([-0.03, 0.03]) + T[1, 3]) / 0.495
    cols = np.floor(u[1]) - np.ceil(u[0]) + 1
    rows = np.floor(v[1]) - np.ceil(v[0]) + 1
    assert np.count_nonzero(E) == cols * rows
    assert abs(cols - 121.2) < 1 and abs(rows - 72.7) < 1


def test_fill_clips_to_the_image_and_skips_degenerate_triangles():
    from binpick_cli.geometry import raster

    tri = np.array([[[-5.0, -5.0], [20.0, -5.0], [-5.0, 20.0]],  # over the top-left corner
                    [[3.0, 3.0], [6.0, 6.0], [9.0, 9.0]]])  # a line: no area
    got = raster.fill_triangles(tri, 8, 10)
    assert np.array_equal(got, _centres_in_triangles(tri[:1], 8, 10))
    assert raster.fill_triangles(tri[1:], 8, 10).sum() == 0
    with pytest.raises(ValueError, match="tri_xy"):
        raster.fill_triangles(np.full((1, 3, 2), np.nan), 4, 4)
    # a vertex on a pixel centre is inside (its edges' formula rounds past it in x)
    apex = np.array([[[3.0, 7.0], [-8.5192996417886, -46.58390133348453], [-31.89965849927835, -21.221771861394124]]])
    assert raster.fill_triangles(apex, 8, 8)[7, 3]
    assert np.array_equal(raster.fill_triangles(apex, 8, 8), _centres_in_triangles(apex[0:1], 8, 8))
    # far-off vertices clip, not wrap around
    far = np.array([[[0.0, 0.0], [5.0, 1e19], [5.0, -1e19]]])
    assert np.array_equal(raster.fill_triangles(far, 4, 8), _centres_in_triangles(far, 4, 8))
    # row 0 from column 0 (the vertex), the rows below from column 1 (the edges leave x = 0 there)
    assert raster.fill_triangles(far, 4, 8).sum() == 6 + 3 * 5
    # collinear up to round-off: nothing
    assert raster.fill_triangles(np.array([[[0.0, 0.0], [0.1 + 0.2, 0.3], [3.0, 3.0]]]), 5, 5).sum() == 0


def test_hull_points_are_the_convex_hull_of_the_mask():
    """Against cv2.convexHull of every pixel centre and minAreaRect of cv2's outer contours (what
    the compactness used before), on masks with holes, several parts, single pixels and rows."""
    import cv2

    from binpick_cli.geometry import raster

    rng = np.random.default_rng(7)
    masks = [np.zeros((5, 6), bool), np.eye(1, dtype=bool), np.ones((1, 7), bool), np.ones((4, 1), bool)]
    for _ in range(30):
        m = np.zeros((60, 80), np.uint8)
        for _ in range(rng.integers(1, 4)):
            box = ((float(rng.uniform(10, 70)), float(rng.uniform(10, 50))), (float(rng.uniform(1, 40)), float(rng.uniform(1, 30))),
                   float(rng.uniform(0, 180)))
            cv2.fillConvexPoly(m, np.round(cv2.boxPoints(box)).astype(np.int32), 1)
        m[rng.integers(0, 60, 30), rng.integers(0, 80, 30)] = 0  # holes
        masks.append(m.astype(bool))
    for m in masks:
        hull = raster.hull_points(m)
        rows, cols = np.nonzero(m)
        if len(rows) == 0:
            assert hull.shape == (0, 2)
            continue
        every = np.stack([cols, rows], axis=1).astype(np.float32)
        assert cv2.contourArea(hull) == pytest.approx(cv2.contourArea(cv2.convexHull(every)), abs=1e-6)
        # every vertex a pixel of the mask, no three in a row
        assert m[hull[:, 1].astype(int), hull[:, 0].astype(int)].all()
        if len(hull) >= 3:
            a, b, c = hull, np.roll(hull, -1, axis=0), np.roll(hull, -2, axis=0)
            cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
            assert np.all(cross > 0) or np.all(cross < 0)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        ref = cv2.minAreaRect(np.concatenate(contours).reshape(-1, 2).astype(np.float32))
        got = cv2.minAreaRect(hull)
        assert got[1][0] * got[1][1] == pytest.approx(ref[1][0] * ref[1][1], rel=1e-6, abs=1e-9)
        assert sorted(got[1]) == pytest.approx(sorted(ref[1]), abs=1e-3)


@pytest.mark.parametrize("f", [1, 2, 3, 4, 5, 8])
def test_silhouette_equals_counting_covered_sub_pixels(pack, f):
    """The 8-bit block average that thresholds the silhouette against the plain count it
    replaced: a pixel is in when at least half of its f x f sub-pixels are covered."""
    import cv2

    rng = np.random.default_rng(f)
    for _ in range(6):
        T = np.eye(4)
        T[:3, :3] = rotations.matrix_from_axis_angle(rng.normal(size=3), rng.uniform(0, np.pi))
        T[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.9)]
        E, (r0, c0) = instance.silhouette(pack, T, K, DIST, supersample=f)
        uv = instance.project(K, DIST, T, pack.vertices_m)
        h, w = E.shape
        canvas = np.zeros((h * f, w * f), np.uint8)
        sub = ((uv - [c0, r0]) + 0.5) * f - 0.5
        for t in np.round(sub[pack.faces] * 16).astype(np.int32):
            cv2.fillConvexPoly(canvas, t, 1, lineType=cv2.LINE_8, shift=4)
        count = canvas.reshape(h, f, w, f).sum(axis=(1, 3))
        assert np.array_equal(E, 2 * count >= f * f)
        assert 0 < E.sum() < E.size


@pytest.mark.parametrize("r", [0, 1, 3, 5])
def test_keypoints_inside_are_read_off_the_dilated_mask(r):
    """S_inside's test (the mask's pixels at the structuring element's offsets) against cv2.dilate
    read at each keypoint, keypoints outside the crop included."""
    import cv2

    rng = np.random.default_rng(r)
    for _ in range(20):
        mask = np.zeros((40, 50), bool)
        y, x = rng.integers(0, 35), rng.integers(0, 45)
        mask[y:y + rng.integers(1, 12), x:x + rng.integers(1, 12)] = True
        mask &= rng.random(mask.shape) < 0.7
        ij = rng.integers(-8, 58, size=(30, 2))
        se = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) if r else np.ones((1, 1), np.uint8)
        grown = cv2.dilate(mask.astype(np.uint8), se)
        inb = (ij[:, 0] >= 0) & (ij[:, 0] < 50) & (ij[:, 1] >= 0) & (ij[:, 1] < 40)
        want = np.zeros(30, bool)
        want[inb] = grown[ij[inb, 1], ij[inb, 0]] > 0
        np.testing.assert_array_equal(instance._near_mask(mask, ij, instance._ellipse_offsets(r)), want)


def test_oks_sigmas_must_match_the_keypoints(pack):
    import dataclasses

    T = pose()
    mask, kp = whole(pack, T)
    cls = dataclasses.replace(pack.classes[0], kpt_oks_sigmas=[0.05, 0.05, 0.05])
    bad = dataclasses.replace(pack, classes=[cls, *pack.classes[1:]])
    with pytest.raises(ValueError, match="kpt_oks_sigmas"):
        instance.scores(mask, kp, np.ones(4), np.ones(4, bool), bad, 0, T, K, DIST, P)


def test_scores_pixel_figures_are_the_silhouette_hulls_and_dilated_mask_step_by_step(pack):
    """The one compiled call of scores() against silhouette(), raster.hull_points, the mask's
    count and _near_mask, each on its own, on occluded parts at random poses."""
    from binpick_cli.geometry import raster

    rng = np.random.default_rng(7)
    r = int(np.ceil(P.inside_tolerance_px))
    for _ in range(12):
        T = np.eye(4)
        T[:3, :3] = rotations.matrix_from_axis_angle(rng.normal(size=3), rng.uniform(0, np.pi))
        T[:3, 3] = [rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.4, 0.9)]
        mask, kp = whole(pack, T)
        mask[:, : int(rng.uniform(200, 400))] &= rng.random() < 0.5  # occluded (or not) on the left
        kp = kp + rng.normal(0, 3, kp.shape)
        uv = instance.project(K, DIST, T, pack.vertices_m)
        canvas, (h, w), _ = instance._coverage_canvas(pack, uv, 4)
        E, _ = instance.silhouette(pack, T, K, DIST)
        ij = np.round(kp).astype(np.int64)
        area_e, hull_e, area_m, hull_m, n_near = instance._area_terms(
            canvas.view(np.uint32), h, w, 8, mask, ij, instance._ellipse_offsets(r))
        assert area_e == E.sum() and area_m == mask.sum()
        assert np.array_equal(hull_e, raster.hull_points(E)) and np.array_equal(hull_m, raster.hull_points(mask))
        assert n_near == instance._near_mask(mask, ij, instance._ellipse_offsets(r)).sum()
