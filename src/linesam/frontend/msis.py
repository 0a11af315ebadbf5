"""Mechanically scanned imaging sonar (MSIS) front-end: beam processing and line voting.

Beam processing (:class:`BeamConfig`): bins above ``threshold`` between the near-field mask
``min_range`` and the far-field mask ``max_range``, optionally only the ``max_returns``
strongest of each beam. Each return is placed with the sonar pose **at its own beam's time**
(the pose source is dead reckoning or a SLAM estimate), which removes the motion distortion
of a slowly rotating head.

Line extraction by voting after Ribas et al. (2008) (:class:`VotingConfig`): a buffer holds the
returns of the latest ``buffer_angle`` (half a turn) of head rotation; at each extraction they
are expressed in the vehicle frame of the extraction time and every return votes, once per
cell, for all lines ``(rho, theta)`` it could belong to: bearings across the beam ``aperture``
and line normals within ``max_incidence`` of the beam. The accumulator has the sonar's
resolution (``theta_step`` x ``rho_step``). The best cell is accepted when it has at least
``min_votes`` votes and the sector holding it has been fully scanned: its voters' beams lie
inside the buffered sweep with ``edge_beams`` beams of margin at both ends (the head has swept
past the line, and the line was not cut off by the start of the buffer) and its voters'
beam-centre points, fitted by total least squares, lie along it within ``max_fit_angle_deg``
(checked when the buffer holds several passes of a sector scan; a peak that fails is blocked
and the next best tried; optionally ``max_bend_deg`` rejects a support of two bent runs, a
corner); the line's Gaussian
comes from the spread of the cells its voters voted for near the peak (plus the cell's
quantisation variance); a line whose voters span less than ``min_length`` is dropped as a
fragment; its voters are removed from the buffer, and the search repeats (at most
``max_lines`` per extraction).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from numpy.typing import NDArray

from linesam.config import ConfigSection, Range, check_range
from linesam.geometry.angles import TWO_PI, angle_diff, wrap_angle
from linesam.geometry.lines import normalise, project_to_line
from linesam.geometry.transforms import transform_point_to_vehicle


@dataclass(frozen=True)
class BeamConfig(ConfigSection):
    """Intensity ``threshold`` (0-255), near/far masks [m], strongest returns per beam (0: all)."""

    threshold: Annotated[int, Range(0, 255)] = 60
    min_range: Annotated[float, Range(0.0, 1000.0)] = 1.5
    max_range: Annotated[float, Range(0.0, 1000.0)] = 30.0
    max_returns: Annotated[int, Range(0, 10_000)] = 3

    def validate(self, where: str) -> None:
        check_range(where, "max_range", self.max_range, self.min_range, 1000.0)


@dataclass(frozen=True)
class VotingConfig(ConfigSection):
    """Voting parameters (angles in degrees, distances in metres)."""

    buffer_angle_deg: Annotated[float, Range(10.0, 360.0)] = 180.0
    aperture_deg: Annotated[float, Range(0.0, 45.0)] = 3.0
    aperture_samples: Annotated[int, Range(1, 101)] = 3
    max_incidence_deg: Annotated[float, Range(0.0, 89.0)] = 60.0
    theta_step_deg: Annotated[float, Range(0.01, 30.0)] = 1.8
    rho_step: Annotated[float, Range(1e-3, 10.0)] = 0.1
    min_votes: Annotated[int, Range(1, 1_000_000)] = 18
    max_lines: Annotated[int, Range(1, 1000)] = 10
    window_cells: Annotated[int, Range(0, 100)] = 3
    edge_beams: Annotated[int, Range(0, 10_000)] = 3
    #: shortest segment [m] a line is accepted from (0: any). A sector edge cuts walls short:
    #: on the marina sector re-simulation (true poses, 150 steps, sonar seeds 0-3 and
    #: 100000-100003) lines under 3 m had RMS angle errors of 7.8-8.4 deg against a modelled
    #: 4.1 deg (their vote spread is confined to the peak window), 50-70 % lay over 1 m d_h from
    #: their wall; a sweeping 90 deg sector made 10 of ~345 lines that short per 4 seeds, the
    #: continuous scan none of ~480. Their voters are consumed, so they make no other line.
    #: Chosen in-sample on those seeds (linesam.evaluation.seed_roles).
    min_length: Annotated[float, Range(0.0, 1000.0)] = 3.0
    #: largest angle [deg] between the voted line and the total-least-squares line through its
    #: voters' beam-centre points (0: no check). A return votes for every line through its
    #: beam's aperture (1 m across at 20 m), so on a short run, or at a corner where two walls
    #: meet at a shallow angle, a cell rotated off the returns' own line can win; such a peak is
    #: rejected (its cell blocked, its voters kept for the other cells). Sector scans only (the
    #: buffer holding several passes, :attr:`VotingExtractor.multi_pass`): on the continuous
    #: scan it cost the EKF on sonar seed 100000 (walls 28 -> 23, aligned ATE 1.71 -> 1.99 m,
    #: `linesam marina --simulate-sonar`) for 3 fewer ghost measurements. Measured on the marina
    #: whole mission, sonar seed 100000 (scripts/diag_sector_corners.py): the ghost lines'
    #: angle error against their wall was 5.8 deg median (good lines 1.3) while their voters'
    #: own fit was 3.8 deg off; 26 % of ghosts held returns of two walls. With 0 / 2 / 3 deg
    #: the plan policy's ghost line measurements were 94 / 48 / 59 (of ~1060). But the final
    #: map did not follow (plan, whole mission, tuning seeds, 0 -> 2 deg): seed 100000 ATE
    #: 2.22 -> 2.52 m, walls 27 -> 20, ghosts 18 -> 28; seed 100001 ATE 1.98 -> 2.54 m,
    #: walls 17 -> 23, ghosts 31 -> 25 (scripts/diag_sector_mission.py). So it is off by default.
    max_fit_angle_deg: Annotated[float, Range(0.0, 90.0)] = 0.0
    #: largest bend [deg] of a line's support (0: no check): the voters' beam-centre points,
    #: ordered along the line, are split where two total-least-squares lines fit them best
    #: (each side at least a quarter of them); when the two sides' lines differ by more than
    #: this and the split is significant (F test, p < 0.001), the voters are two walls meeting
    #: at a corner: the peak is rejected and the smaller side's returns wait for the next
    #: extraction, so the larger side makes its own line.
    max_bend_deg: Annotated[float, Range(0.0, 90.0)] = 0.0


def beam_returns(bins: NDArray, bin_size: float, cfg: BeamConfig) -> tuple[NDArray, NDArray,
                                                                           NDArray]:
    """``(beam index, range [m], intensity)`` of the selected returns of a chunk of beams."""
    _n, nb = bins.shape
    rng = (np.arange(nb) + 0.5) * bin_size
    mask = (bins >= cfg.threshold) & (rng >= cfg.min_range)[None] & (rng <= cfg.max_range)[None]
    if cfg.max_returns > 0:
        inten = np.where(mask, bins.astype(np.int32), -1)
        k = min(cfg.max_returns, nb)
        top = np.argpartition(-inten, k - 1, axis=1)[:, :k]
        keep = np.zeros_like(mask)
        np.put_along_axis(keep, top, True, axis=1)
        mask &= keep
    b, j = np.nonzero(mask)
    return b, rng[j], bins[b, j].astype(float)


@dataclass
class Returns:
    """Buffered returns in the odometry (map) frame: sonar origin ``o`` (K, 2), bearing ``b``
    (K,), range ``r`` (K,), intensity ``w`` (K,), the head's cumulative rotation ``rot`` (K,)
    when the beam was taken, and the beam's time ``t`` (K,)."""

    o: NDArray
    b: NDArray
    r: NDArray
    w: NDArray
    rot: NDArray
    t: NDArray

    @staticmethod
    def empty() -> Returns:
        z = np.zeros(0)
        return Returns(np.zeros((0, 2)), z, z.copy(), z.copy(), z.copy(), z.copy())

    def __len__(self) -> int:
        return len(self.r)

    def take(self, m) -> Returns:
        return Returns(self.o[m], self.b[m], self.r[m], self.w[m], self.rot[m], self.t[m])

    @staticmethod
    def concat(a: Returns, b: Returns) -> Returns:
        return Returns(np.concatenate([a.o, b.o]), np.concatenate([a.b, b.b]),
                       np.concatenate([a.r, b.r]), np.concatenate([a.w, b.w]),
                       np.concatenate([a.rot, b.rot]), np.concatenate([a.t, b.t]))


@dataclass
class ExtractedLines:
    """Lines in the vehicle frame at the extraction time: ``z`` (M, 2) normal form, ``R``
    (M, 2, 2), ``segments`` (M, 2, 2) end points of the voters, ``votes`` (M,)."""

    z: NDArray
    R: NDArray
    segments: NDArray
    votes: NDArray


class VotingExtractor:
    """The half-turn buffer and the voting line extractor (see the module docstring)."""

    def __init__(self, cfg: VotingConfig) -> None:
        self.cfg = cfg
        self.buffer = Returns.empty()
        self.rotation = 0.0  # cumulative head rotation of the newest beam [rad]
        self.n_theta = round(360.0 / cfg.theta_step_deg)
        self.dth = TWO_PI / self.n_theta
        self._last_angle: float | None = None
        self.step = np.deg2rad(1.8)  # angular step between beams, updated from the data
        self._direction = 0.0  # sign of the head's latest rotation step
        self._reversal_rot = -np.inf  # cumulative rotation at the head's latest reversal
        #: per line of the latest :meth:`extract`, its voters' indices into the buffer as it
        #: was before that extraction (for diagnostics: which returns made which line)
        self.last_voters: list[NDArray] = []

    def add_beams(self, sonar_poses: NDArray, angles: NDArray, times: NDArray,
                  beam_idx: NDArray, ranges: NDArray, intensity: NDArray) -> None:
        """Add one chunk: ``sonar_poses`` (n, 3) map frame at each beam's time (heading
        includes the mounting yaw), transducer ``angles`` (n,), the returns of those beams."""
        prev = self._last_angle if self._last_angle is not None else angles[0]
        d = angle_diff(np.r_[prev, angles[:-1]], angles) * -1.0  # rotation from beam to beam
        steps = np.cumsum(np.abs(d))
        if len(d) > 1:
            self.step = float(np.median(np.abs(d[1:]))) or self.step
        rot = self.rotation + steps
        sg = np.sign(d)
        turn = np.r_[self._direction, sg[sg != 0]]
        rev = np.flatnonzero((turn[1:] != turn[:-1]) & (turn[:-1] != 0))
        if len(rev):  # the head reversed (a sector scan): the rotation at the last reversal
            self._reversal_rot = float(rot[sg != 0][rev[-1]])
        self._direction = float(turn[-1])
        if len(angles):
            self.rotation = float(rot[-1])
            self._last_angle = float(angles[-1])
        bearing = sonar_poses[:, 2] + angles
        new = Returns(sonar_poses[beam_idx, :2], bearing[beam_idx], ranges, intensity,
                      rot[beam_idx], times[beam_idx])
        self.buffer = Returns.concat(self.buffer, new)
        keep = self.buffer.rot >= self.rotation - np.deg2rad(self.cfg.buffer_angle_deg)
        self.buffer = self.buffer.take(keep)

    def _votes(self, o, b, r):
        c = self.cfg
        ap = np.deg2rad(c.aperture_deg)
        offs = np.linspace(-ap / 2, ap / 2, c.aperture_samples) if c.aperture_samples > 1 \
            else np.zeros(1)
        n_inc = int(np.floor(np.deg2rad(c.max_incidence_deg) / self.dth))
        bb = b[:, None] + offs[None, :]  # (K, A)
        qx = o[:, 0, None] + r[:, None] * np.cos(bb)
        qy = o[:, 1, None] + r[:, None] * np.sin(bb)
        th_idx = np.rint(bb[:, :, None] / self.dth).astype(np.int64) + np.arange(-n_inc,
                                                                                  n_inc + 1)
        th = th_idx * self.dth  # (K, A, I)
        rho = qx[:, :, None] * np.cos(th) + qy[:, :, None] * np.sin(th)
        ri = np.floor(rho / c.rho_step).astype(np.int64)
        ti = np.mod(th_idx, self.n_theta)
        ok = ri >= 0
        ret = np.broadcast_to(np.arange(len(r))[:, None, None], ri.shape)
        return ret[ok], ti[ok], ri[ok]

    def extract(self, vehicle_pose: NDArray) -> ExtractedLines:
        """Extract lines in the vehicle frame of ``vehicle_pose`` (map frame) from the buffer."""
        c = self.cfg
        out_z: list = []
        out_R: list = []
        out_seg: list = []
        out_v: list = []
        self.last_voters = []
        if len(self.buffer) == 0:
            return _empty_lines()
        buf = self.buffer
        o = transform_point_to_vehicle(vehicle_pose, buf.o)
        b = wrap_angle(buf.b - vehicle_pose[2])
        alive = np.ones(len(buf), dtype=bool)
        ret, ti, ri = self._votes(o, b, buf.r)
        n_rho = int(ri.max()) + 1 if len(ri) else 1
        cell = ti * n_rho + ri
        # one vote per (return, cell)
        pair = np.unique(ret * (self.n_theta * n_rho) + cell)
        ret_u, cell_u = pair // (self.n_theta * n_rho), pair % (self.n_theta * n_rho)
        px = o[:, 0] + buf.r * np.cos(b)  # the returns' beam-centre points (vehicle frame)
        py = o[:, 1] + buf.r * np.sin(b)
        blocked = np.zeros(self.n_theta * n_rho, dtype=bool)  # sector not fully scanned yet
        found = 0
        rejected = 0
        passes = self.multi_pass
        deferred = np.zeros(len(buf), dtype=bool)
        while found < c.max_lines:
            use = alive[ret_u] & ~deferred[ret_u]
            if not np.any(use):
                break
            acc = np.bincount(cell_u[use], minlength=self.n_theta * n_rho)
            acc[blocked] = 0
            best = int(np.argmax(acc))
            if acc[best] < c.min_votes:
                break
            t_best, r_best = divmod(best, n_rho)
            voters = np.unique(ret_u[(cell_u == best) & use])
            # the line's support: every live return near the candidate line (not only this
            # cell's voters), so a line is never accepted from a part of its returns
            th, rh = t_best * self.dth, (r_best + 0.5) * c.rho_step
            near = alive & (np.abs(px * np.cos(th) + py * np.sin(th) - rh)
                            <= 3 * c.rho_step + buf.r * np.deg2rad(c.aperture_deg))
            support = near | np.isin(np.arange(len(buf)), voters)
            if not self._sector_scanned(buf.rot[support]):
                # an incomplete line: its returns wait for a later extraction and may not
                # make up other (partial) lines now
                deferred |= support
                blocked[best] = True
                continue
            pts = np.stack([px[voters], py[voters]], axis=1)
            if c.max_fit_angle_deg > 0 and passes and \
                    _fit_angle(pts, th) > np.deg2rad(c.max_fit_angle_deg):
                rejected += 1  # a peak its voters do not line up with (max_fit_angle_deg)
                if rejected > _MAX_REJECTED:
                    break
                blocked[best] = True
                continue
            if c.max_bend_deg > 0 and passes:
                minor = _bent_minority(pts, th, np.deg2rad(c.max_bend_deg))
                if minor is not None:
                    rejected += 1  # two collinear runs: the smaller waits (max_bend_deg)
                    if rejected > _MAX_REJECTED:
                        break
                    deferred[voters[minor]] = True
                    continue
            line, R = self._gaussian(voters, ret_u, cell_u, alive, t_best, r_best, n_rho)
            s = project_to_line(line, pts)
            if s.max() - s.min() < c.min_length:  # a fragment (see VotingConfig.min_length)
                alive[voters] = False
                continue
            found += 1
            foot = line[0] * np.array([np.cos(line[1]), np.sin(line[1])])
            dirv = np.array([-np.sin(line[1]), np.cos(line[1])])
            out_z.append(line)
            out_R.append(R)
            out_seg.append(np.stack([foot + s.min() * dirv, foot + s.max() * dirv]))
            out_v.append(int(acc[best]))
            self.last_voters.append(voters)
            alive[voters] = False
        self.buffer = buf.take(alive)
        if not out_z:
            return _empty_lines()
        return ExtractedLines(np.array(out_z), np.array(out_R), np.array(out_seg),
                              np.array(out_v))

    @property
    def multi_pass(self) -> bool:
        """The buffer holds several passes of a sector scan (the head reversed within its
        ``buffer_angle``): only then do the support checks (``max_fit_angle_deg``,
        ``max_bend_deg``) apply, so a continuous scan's lines are those of the plain voting."""
        return self._reversal_rot > self.rotation - np.deg2rad(self.cfg.buffer_angle_deg)

    def _sector_scanned(self, voter_rot: NDArray) -> bool:
        """The sector holding the line has been fully scanned: its voters' beams lie inside the
        buffered sweep with ``edge_beams`` beams of margin on both sides, so the head has swept
        past the line's angular extent (no more votes will come) and its start is not cut off."""
        margin = self.cfg.edge_beams * self.step
        oldest = self.rotation - np.deg2rad(self.cfg.buffer_angle_deg)
        return bool(voter_rot.min() - oldest >= margin and self.rotation - voter_rot.max()
                    >= margin)

    def _gaussian(self, voters, ret_u, cell_u, alive, t_best, r_best, n_rho):
        c = self.cfg
        sel = np.isin(ret_u, voters) & alive[ret_u]
        t_c, r_c = np.divmod(cell_u[sel], n_rho)
        dt = ((t_c - t_best + self.n_theta // 2) % self.n_theta) - self.n_theta // 2
        win = (np.abs(dt) <= c.window_cells) & (np.abs(r_c - r_best) <= 3 * c.window_cells)
        th = (t_best + dt[win]) * self.dth
        rho = (r_c[win] + 0.5) * c.rho_step
        if len(th) < 3:
            th = np.array([t_best * self.dth])
            rho = np.array([(r_best + 0.5) * c.rho_step])
        mean = np.array([rho.mean(), th.mean()])
        cov = np.cov(np.stack([rho, th]), bias=True) if len(th) > 1 else np.zeros((2, 2))
        cov = np.atleast_2d(cov) + np.diag([c.rho_step**2 / 12, self.dth**2 / 12])
        line = normalise(mean)
        if mean[0] < 0:
            cov[0, 1] = cov[1, 0] = -cov[0, 1]
        return line, 0.5 * (cov + cov.T)


#: at most this many peaks rejected by the fit-angle check per extraction (bounds the work)
_MAX_REJECTED = 200


def _fit_angle(pts: NDArray, theta: float) -> float:
    """Angle [rad, 0..pi/2] between the normal ``theta`` and the normal of the total-least-
    squares line through ``pts`` (K, 2); 0 for fewer than 3 points."""
    if len(pts) < 3:
        return 0.0
    c = pts - pts.mean(axis=0)
    _, vec = np.linalg.eigh(c.T @ c)
    th_fit = np.arctan2(vec[1, 0], vec[0, 0])  # the smallest eigenvalue's vector: the normal
    return float(abs(angle_diff(2 * theta, 2 * th_fit)) / 2)


def _bent_minority(pts: NDArray, theta: float, max_bend: float) -> NDArray | None:
    """The smaller side (a boolean mask over ``pts`` (K, 2)) when the points, ordered along the
    line of normal ``theta``, are two straight runs bent by more than ``max_bend`` [rad] (the
    best split of two total-least-squares lines, each side at least a quarter of the points,
    significant by an F test at p < 0.001); else None."""
    k = len(pts)
    if k < 12:
        return None
    d = np.array([-np.sin(theta), np.cos(theta)])
    order = np.argsort(pts @ d)
    p = pts[order]
    n = np.arange(1, k + 1)[:, None]
    # prefix sums of the points' moments: every split's two TLS fits in one pass
    s1 = np.cumsum(p, axis=0)
    s2 = np.cumsum(np.stack([p[:, 0] ** 2, p[:, 0] * p[:, 1], p[:, 1] ** 2], axis=1), axis=0)

    def fits(m1, m2, cnt):
        mean = m1 / cnt
        cxx = m2[:, 0] / cnt[:, 0] - mean[:, 0] ** 2
        cxy = m2[:, 1] / cnt[:, 0] - mean[:, 0] * mean[:, 1]
        cyy = m2[:, 2] / cnt[:, 0] - mean[:, 1] ** 2
        tr, det = cxx + cyy, cxx * cyy - cxy**2
        lam = tr / 2 - np.sqrt(np.maximum(tr**2 / 4 - det, 0.0))  # smallest eigenvalue
        ang = 0.5 * np.arctan2(2 * cxy, cxx - cyy)  # the direction of the largest
        return lam * cnt[:, 0], ang

    lo, hi = max(k // 4, 5), k - max(k // 4, 5)
    if hi <= lo:
        return None
    i = np.arange(lo, hi)  # the left side holds points [0, i)
    sse_l, ang_l = fits(s1[i - 1], s2[i - 1], n[i - 1].astype(float))
    sse_r, ang_r = fits(s1[-1] - s1[i - 1], s2[-1] - s2[i - 1], (k - n[i - 1]).astype(float))
    sse2 = sse_l + sse_r
    j = int(np.argmin(sse2))
    sse1, _ = fits(s1[-1:], s2[-1:], np.array([[float(k)]]))
    bend = abs(float(angle_diff(2 * ang_l[j], 2 * ang_r[j]))) / 2
    f = ((sse1[0] - sse2[j]) / 3) / max(sse2[j] / (k - 6), 1e-12)
    if bend <= max_bend or f < _F_CRIT(k - 6):
        return None
    minor = np.zeros(k, dtype=bool)
    left = i[j] <= k - i[j]
    minor[order[: i[j]] if left else order[i[j]:]] = True
    return minor


@functools.lru_cache(maxsize=4096)
def _F_CRIT(dof: int) -> float:
    """The 0.999 quantile of F(3, dof) (a split adds three parameters)."""
    from scipy.stats import f as f_dist

    return float(f_dist.ppf(0.999, 3, max(dof, 1)))


def _empty_lines() -> ExtractedLines:
    return ExtractedLines(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)),
                          np.zeros(0, dtype=np.int64))
