import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.frontend.msis import BeamConfig, VotingConfig, VotingExtractor, beam_returns
from linesam.frontend.pointcloud import PointCloudConfig, extract_lines_pointcloud, fit_line
from linesam.geometry import d_h
from linesam.geometry.segments import ray_segment_hits, segment_lines


def test_beam_returns_masks_and_strongest():
    bins = np.zeros((2, 100), dtype=np.uint8)
    bins[0, [5, 30, 31, 60, 99]] = [200, 100, 150, 120, 250]
    bins[1, 40] = 50  # below threshold
    b, r, w = beam_returns(bins, 0.1, BeamConfig(threshold=60, min_range=1.0, max_range=9.0,
                                                 max_returns=2))
    assert list(b) == [0, 0] and np.allclose(sorted(r), [3.15, 6.05]) and set(w) == {150, 120}


STEP = np.deg2rad(1.8)


def _synthetic_scan(walls, pose, n_beams=200, step=STEP, noise=0.03, seed=0):
    """Beams of a static sonar at ``pose`` against walls: one return per beam at the wall."""
    rng = np.random.default_rng(seed)
    angles = np.arange(n_beams) * step
    bearing = pose[2] + angles
    u = np.stack([np.cos(bearing), np.sin(bearing)], 1)
    r = ray_segment_hits(pose[:2], u, walls).min(axis=1)
    hit = np.isfinite(r)
    return angles, hit, r + rng.normal(0, noise, len(r))


def test_voting_recovers_walls_from_a_static_scan():
    walls = np.array([[[4.0, -6.0], [4.0, 6.0]], [[-5.0, 3.0], [6.0, 3.0]],
                      [[-5.0, -5.0], [6.0, -5.0]]])
    pose = np.array([0.3, 0.2, 0.4])
    angles, hit, r = _synthetic_scan(walls, pose, n_beams=300)  # 1.5 turns
    ex = VotingExtractor(VotingConfig(buffer_angle_deg=360.0, min_votes=10))
    poses = np.tile(pose, (len(angles), 1))
    idx = np.flatnonzero(hit)
    ex.add_beams(poses, angles, np.arange(len(angles)) * 0.07, idx, r[idx], np.full(len(idx), 200.))
    lines = ex.extract(pose)
    from linesam.geometry.transforms import h

    truth_v = h(pose, segment_lines(walls)).line
    D = d_h(lines.z[:, None], truth_v[None], np.deg2rad(10))
    assert np.all(D.min(axis=0) < 0.25), D.min(axis=0)
    for i, j in enumerate(D.argmin(axis=1)):  # the Gaussian covers the truth
        e = lines.z[i] - truth_v[j]
        e[1] = np.angle(np.exp(1j * e[1]))
        assert e @ np.linalg.solve(lines.R[i], e) < 30
    assert len(ex.buffer) < len(idx) * 0.5  # winning returns were removed


def test_voting_waits_until_the_sector_is_scanned():
    walls = np.array([[[4.0, -6.0], [4.0, 6.0]]])
    pose = np.zeros(3)
    angles, hit, r = _synthetic_scan(walls, pose, n_beams=30)  # 54 deg: < 2 x 60 deg sector
    ex = VotingExtractor(VotingConfig(min_votes=5))
    idx = np.flatnonzero(hit)
    ex.add_beams(np.tile(pose, (30, 1)), angles, np.zeros(30), idx, r[idx], np.ones(len(idx)))
    assert len(ex.extract(pose).z) == 0


def test_voting_drops_fragments_shorter_than_min_length():
    """A 2 m wall piece and a 12 m wall: with min_length 3 m only the long wall is a line, the
    fragment's returns make no other line; with min_length 0 both are lines."""
    walls = np.array([[[4.0, -6.0], [4.0, 6.0]], [[-6.0, 3.0], [-4.0, 3.0]]])
    pose = np.zeros(3)
    angles, hit, r = _synthetic_scan(walls, pose, n_beams=300, noise=0.02)
    idx = np.flatnonzero(hit)

    def lines(min_length):
        ex = VotingExtractor(VotingConfig(buffer_angle_deg=360.0, min_votes=5,
                                          min_length=min_length))
        ex.add_beams(np.tile(pose, (len(angles), 1)), angles, np.arange(len(angles)) * 0.07,
                     idx, r[idx], np.full(len(idx), 200.0))
        out = ex.extract(pose)
        return out, np.linalg.norm(out.segments[:, 1] - out.segments[:, 0], axis=1)

    every, len_every = lines(0.0)
    assert np.sum(len_every < 3.0) >= 1  # the fragment
    assert np.any(np.abs(every.z[:, 1] - np.pi / 2) < 0.3)
    kept, length = lines(3.0)
    assert len(kept.z) >= 1 and np.all(length >= 3.0)
    np.testing.assert_allclose(kept.z[:, 0], 4.0, atol=0.2)  # only the long wall's lines
    np.testing.assert_allclose(kept.z[:, 1], 0.0, atol=0.05)


def _sector_passes(walls, seed, cfg, half_deg=45.0, passes=3, per_beam=3, noise=0.1):
    """A static sonar at the origin sweeping ``passes`` times across +- ``half_deg``, ``per_beam``
    returns per beam (range noise ``noise`` m), as a sector scan's buffer holds them; the
    extracted lines, and per line the walls its voters hit (index per voter)."""
    rng = np.random.default_rng(seed)
    half = np.deg2rad(half_deg)
    one = -half + STEP * np.arange(round(2 * half / STEP) + 1)
    angles = np.concatenate([one if k % 2 == 0 else one[::-1] for k in range(passes)])
    hits = ray_segment_hits(np.zeros(2), np.stack([np.cos(angles), np.sin(angles)], 1), walls)
    r, wall = hits.min(axis=1), hits.argmin(axis=1)
    idx = np.repeat(np.flatnonzero(np.isfinite(r)), per_beam)
    ex = VotingExtractor(cfg)
    ex.add_beams(np.zeros((len(angles), 3)), angles, np.arange(len(angles)) * 0.07, idx,
                 r[idx] + rng.normal(0, noise, len(idx)), np.full(len(idx), 200.0))
    out = ex.extract(np.zeros(3))
    return out, [wall[idx][v] for v in ex.last_voters]


def _corner(length=6.0, dist=15.0, angle_deg=40.0):
    """Two walls ``length`` m long meeting at ``dist`` m ahead, bent by ``angle_deg``."""
    a = np.deg2rad(angle_deg)
    c = np.array([dist, 0.0])
    return np.array([[c + [0.0, -length], c],
                     [c, c + length * np.array([-np.sin(a), np.cos(a)])]])


def _spans(voter_walls) -> int:
    """Lines whose voters hold at least 20 % of each of the two walls."""
    return sum(int(np.min(np.bincount(w, minlength=2)) >= 0.2 * len(w)) for w in voter_walls)


def test_voting_corner_makes_no_line_spanning_both_walls():
    """Two 6 m walls meeting at 40 deg, 15 m ahead, three sector passes: without the bend check
    some seeds give a line whose voters lie on both walls; with max_bend_deg none does, and
    both walls are still found (d_h < 0.5 m) on every seed."""
    walls = _corner()
    truth = segment_lines(walls)
    off = VotingConfig(min_votes=18, max_bend_deg=0.0, max_fit_angle_deg=0.0)
    on = VotingConfig(min_votes=18, max_bend_deg=5.0)
    assert sum(_spans(_sector_passes(walls, s, off)[1]) for s in range(8)) >= 1
    for s in range(8):
        out, vw = _sector_passes(walls, s, on)
        assert _spans(vw) == 0, s
        D = d_h(out.z[:, None], truth[None], np.deg2rad(10))
        assert np.all(D.min(axis=0) < 0.5), (s, D)


def test_voting_bend_check_keeps_a_straight_wall():
    """A straight 12 m wall 15 m ahead: the bend check changes nothing (the same lines, each on
    the wall)."""
    walls = np.array([[[15.0, -6.0], [15.0, 6.0]]])
    for s in range(4):
        lines = [_sector_passes(walls, s, VotingConfig(min_votes=18, max_bend_deg=b))[0]
                 for b in (0.0, 5.0)]
        for out in lines:
            assert len(out.z) >= 1, s
            np.testing.assert_allclose(out.z, np.tile([15.0, 0.0], (len(out.z), 1)), atol=0.15)
        np.testing.assert_array_equal(lines[0].z, lines[1].z)


def test_support_checks_only_on_sector_passes():
    """The head reversing within the buffer (a sector scan) turns the support checks on; a
    continuous scan's lines are the plain voting's, whatever max_fit_angle_deg says."""
    walls = np.array([[[4.0, -6.0], [4.0, 6.0]], [[-5.0, 3.0], [6.0, 3.0]]])
    pose = np.zeros(3)
    angles, hit, r = _synthetic_scan(walls, pose, n_beams=300)
    idx = np.flatnonzero(hit)
    outs = []
    for fit in (0.0, 2.0, 0.01):
        ex = VotingExtractor(VotingConfig(buffer_angle_deg=360.0, min_votes=10,
                                          max_fit_angle_deg=fit))
        ex.add_beams(np.tile(pose, (len(angles), 1)), angles, np.arange(len(angles)) * 0.07,
                     idx, r[idx], np.full(len(idx), 200.0))
        assert not ex.multi_pass
        outs.append(ex.extract(pose))
    assert len(outs[0].z) >= 2
    for o in outs[1:]:
        np.testing.assert_array_equal(o.z, outs[0].z)
    walls1 = walls[:1] + np.array([11.0, 0.0])  # 15 m ahead, swept three times
    ex = VotingExtractor(VotingConfig(min_votes=18, max_fit_angle_deg=0.01))
    one = -np.pi / 4 + STEP * np.arange(51)
    ang = np.r_[one, one[::-1], one]
    ex.add_beams(np.zeros((len(ang), 3)), ang, np.arange(len(ang)) * 0.07, np.zeros(0, int),
                 np.zeros(0), np.zeros(0))
    assert ex.multi_pass
    out, _ = _sector_passes(walls1, 0, VotingConfig(min_votes=18, max_fit_angle_deg=0.01))
    ref, _ = _sector_passes(walls1, 0, VotingConfig(min_votes=18, max_fit_angle_deg=0.0))
    assert len(ref.z) >= 1 and len(out.z) < len(ref.z)  # an impossible limit: lines rejected


def test_fit_angle_of_points_against_a_normal():
    from linesam.frontend.msis import _fit_angle

    rng = np.random.default_rng(2)
    s = np.linspace(-4, 4, 40)
    th = 0.7
    pts = 10 * np.array([np.cos(th), np.sin(th)]) + s[:, None] * np.array([-np.sin(th),
                                                                             np.cos(th)])
    pts += rng.normal(0, 0.02, pts.shape)
    assert _fit_angle(pts, th) < np.deg2rad(0.5)
    assert _fit_angle(pts, th + np.pi) < np.deg2rad(0.5)  # the twin: the same line
    assert abs(_fit_angle(pts, th + np.deg2rad(5)) - np.deg2rad(5)) < np.deg2rad(0.5)
    assert _fit_angle(pts[:2], th + 1.0) == 0.0  # too few points: no check


def test_bent_minority_splits_a_corner_not_a_line():
    from linesam.frontend.msis import _bent_minority

    rng = np.random.default_rng(1)
    s = np.linspace(-3, 3, 60)
    straight = np.c_[np.full(60, 10.0) + rng.normal(0, 0.05, 60), s]
    assert _bent_minority(straight, 0.0, np.deg2rad(5)) is None
    a = np.deg2rad(30)  # the upper 20 points bend away by 30 deg
    bent = straight.copy()
    up = s > 1.0
    bent[up, 0] = 10.0 - (s[up] - 1.0) * np.tan(a)
    minor = _bent_minority(bent, 0.0, np.deg2rad(5))
    assert minor is not None and minor.sum() < 30
    assert np.mean(minor[up]) > 0.8 and np.mean(minor[~up]) < 0.1
    assert _bent_minority(bent, 0.0, np.deg2rad(40)) is None  # a bend below the limit


@settings(max_examples=30, deadline=None)
@given(st.floats(0.5, 10.0), st.floats(-np.pi, np.pi), st.integers(0, 1000))
def test_tls_fit_and_covariance(rho, theta, seed):
    rng = np.random.default_rng(seed)
    n = np.array([np.cos(theta), np.sin(theta)])
    d = np.array([-n[1], n[0]])
    t = rng.uniform(-4, 4, 200)
    pts = rho * n + t[:, None] * d + rng.normal(0, 0.05, 200)[:, None] * n
    line, cov, rms = fit_line(pts)
    assert d_h(line, [rho, theta], 1.0) < 0.05 and rms < 0.1
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_pointcloud_route_with_outliers():
    rng = np.random.default_rng(1)
    t = rng.uniform(-3, 3, 150)
    a = np.c_[np.full(150, 5.0), t] + rng.normal(0, 0.03, (150, 2))
    b = np.c_[t - 1, np.full(150, -4.0)] + rng.normal(0, 0.03, (150, 2))
    noise = rng.uniform(-8, 8, (15, 2))
    lines = extract_lines_pointcloud(np.vstack([a, b, noise]), PointCloudConfig())
    truth = np.array([[5.0, 0.0], [4.0, -np.pi / 2]])
    assert len(lines.z) == 2
    D = d_h(lines.z[:, None], truth[None], np.deg2rad(10))
    assert np.all(D.min(axis=1) < 0.1)
