"""A documented text format for line-landmark factor graphs (``writeG2o`` drops custom factors
and vector values, and CustomFactors cannot be pickled, so linesam keeps its own).

One record per line, fields separated by spaces, ``#`` starts a comment. Poses are numbered
``k`` (GTSAM key ``x{k}``), lines ``j`` (key ``l{j}``). Covariances are given as the upper
triangle, row by row. Units: metres and radians, map frame; measurements in the vehicle frame.

::

    LINESAM_GRAPH 1
    PRIOR k x y psi  c_xx c_xy c_xpsi c_yy c_ypsi c_psipsi
    ODOM k dx dy dpsi  c_xx c_xy c_xpsi c_yy c_ypsi c_psipsi     # from pose k-1 to pose k
    HEADING k psi sigma
    SCAN k n  j_1 rho_1 theta_1 r_rr r_rt r_tt  ...  j_n rho_n theta_n r_rr r_rt r_tt
    SCAN_COV k n  c_1_1 c_1_2 ... c_1_2n c_2_2 ... c_2n_2n   # optional: the joint covariance
                            # of the SCAN at pose k (its 2n values (rho_1, theta_1, ...) in the
                            # SCAN's order), which then replaces the SCAN's per-line blocks
    POSE k x y psi          # an estimate (optional)
    LINE j rho theta        # an estimate (optional)
    CIRCLE_PRIOR c cx cy r  c_cxcx c_cxcy c_cxr c_cycy c_cyr c_rr   # circle landmark c (key
                            # c{c}, linesam.factors.circle_factor): its prior; circles are
                            # numbered 0..C-1, each with one prior, r > 0
    CIRCLE_SCAN k c n  mx_1 my_1 rho_1 theta_1 r_rr r_rt r_tt  ...  # n lines measured on
                            # circle c from pose k, each with its segment's midpoint (mx, my)
                            # in the vehicle frame
    CIRCLE c cx cy r        # an estimate (optional; a solve starts a circle without one at
                            # its prior)

Bounds (:data:`linesam.config.DATA_LIMITS`, checked as each field is read): lengths (x, y, dx,
dy, rho, mx, my, cx, cy, r) within +-1e6 m, angles (psi, dpsi, theta, the heading) within
+-1e3 rad, a HEADING sigma in [1e-6, pi] rad, every covariance entry within +-1e6 (the square
of the largest standard deviation) and positive definite; a SCAN or CIRCLE_SCAN has at most
:data:`MAX_SCAN_LINES` lines and a SCAN_COV exactly the fields its n declares (counted before
anything is allocated).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from linesam.config import DATA_LIMITS
from linesam.errors import InputError
from linesam.factors.graph import GraphRecord

HEADER = "LINESAM_GRAPH 1"


def _tri3(C) -> list[float]:
    return [C[0, 0], C[0, 1], C[0, 2], C[1, 1], C[1, 2], C[2, 2]]


def _from_tri3(v) -> np.ndarray:
    a, b, c, d, e, f = v
    return np.array([[a, b, c], [b, d, e], [c, e, f]])


def _tri_name(d: int, i: int) -> str:
    """The name ``c_a_b`` of the ``i``-th value (0-based) of a d x d upper triangle, row by
    row, found without building the triangle's indices."""
    a = 0
    while i >= d - a:
        i -= d - a
        a += 1
    return f"c_{a + 1}_{a + i + 1}"


def _fmt(vals) -> str:
    return " ".join(f"{float(v):.17g}" for v in vals)


def graph_text(rec: GraphRecord, poses: np.ndarray | None = None,
               lines: np.ndarray | None = None) -> str:
    out = [HEADER, "# linesam factor graph; see linesam.factors.graph_io for the format"]
    if rec.prior is not None:
        out.append(f"PRIOR 0 {_fmt(rec.prior[0])} {_fmt(_tri3(rec.prior[1]))}")
    for k, u, Q in rec.odometry:
        out.append(f"ODOM {k} {_fmt(u)} {_fmt(_tri3(Q))}")
    for k, psi, sigma in rec.headings:
        out.append(f"HEADING {k} {_fmt([psi, sigma])}")
    for k, ids, z, R in rec.scans:
        obs = " ".join(f"{j} {_fmt([*zi, Ri[0, 0], Ri[0, 1], Ri[1, 1]])}"
                       for j, zi, Ri in zip(ids, z, R, strict=True))
        out.append(f"SCAN {k} {len(ids)} {obs}")
        if k in rec.scan_covs:
            C = rec.scan_covs[k]
            out.append(f"SCAN_COV {k} {len(ids)} {_fmt(C[np.triu_indices(len(C))])}")
    for c, mean, cov in rec.circle_priors:
        out.append(f"CIRCLE_PRIOR {c} {_fmt(mean)} {_fmt(_tri3(cov))}")
    for k, c, z, R, mid in rec.circle_obs:
        obs = " ".join(_fmt([*m, *zi, Ri[0, 0], Ri[0, 1], Ri[1, 1]])
                       for m, zi, Ri in zip(mid, z, R, strict=True))
        out.append(f"CIRCLE_SCAN {k} {c} {len(z)} {obs}")
    if poses is not None:
        out += [f"POSE {k} {_fmt(p)}" for k, p in enumerate(poses)]
    if lines is not None:
        out += [f"LINE {j} {_fmt(ln)}" for j, ln in enumerate(lines)]
    if poses is not None:
        out += [f"CIRCLE {c} {_fmt(v)}" for c, v in sorted(rec.circle_estimates.items())]
    return "\n".join(out) + "\n"


#: largest pose or line id (GTSAM keys hold 56-bit indices; far more than any graph needs)
MAX_ID = 2**31 - 1
#: most lines in one SCAN, CIRCLE_SCAN or SCAN_COV record
MAX_SCAN_LINES = 10_000
_LEN, _ANG = DATA_LIMITS["length"], DATA_LIMITS["angle"]
_COV = DATA_LIMITS["std_length"] ** 2  # largest magnitude of a covariance entry
#: the bound of each named field (a name's stem: rho_3 -> rho); others are lengths
_ANGLES = {"psi", "dpsi", "theta"}
_TRI3 = ["c_xx", "c_xy", "c_xpsi", "c_yy", "c_ypsi", "c_psipsi"]
_TRI3_CIRCLE = ["c_cxcx", "c_cxcy", "c_cxr", "c_cycy", "c_cyr", "c_rr"]


class _Fields:
    """The fields of one record, with errors naming file, line and field."""

    def __init__(self, path: Path, lineno: int, kind: str, fields: list[str]) -> None:
        self.path, self.lineno, self.kind, self.fields = path, lineno, kind, fields
        self.where = f"{path}:{lineno}: {kind}"

    def error(self, message: str) -> InputError:
        return InputError(f"{self.where} {message}")

    def num(self, i: int, name: str, bound: float | None = None) -> float:
        """A finite number within ``+-bound`` (default: by the field's name, an angle's or a
        length's bound)."""
        text = self._field(i, name)
        try:
            v = float(text)
        except ValueError:
            raise self.error(f"field {name} is not a number: {text!r}") from None
        if not np.isfinite(v):
            raise self.error(f"field {name} is not finite: {text!r}")
        if bound is None:
            bound = _ANG if name.split("_")[0] in _ANGLES else _LEN
        if abs(v) > bound:
            raise self.error(f"field {name} = {v:g} is outside +-{bound:g}")
        return v

    def ident(self, i: int, name: str, lo: int = 0) -> int:
        """A pose or line id (or a count): a whole number in ``[lo, MAX_ID]``."""
        text = self._field(i, name)
        try:
            v = int(text)
        except ValueError:
            raise self.error(f"field {name} is not a whole number: {text!r}") from None
        if not lo <= v <= MAX_ID:
            raise self.error(f"field {name} = {v} is outside [{lo}, {MAX_ID}]")
        return v

    def positive(self, i: int, name: str) -> float:
        v = self.num(i, name)
        if v <= 0:
            raise self.error(f"field {name} must be positive, got {v!r}")
        return v

    def cov3(self, start: int, names: list[str] = _TRI3) -> np.ndarray:
        return self._pd(_from_tri3([self.num(start + i, nm, _COV)
                                    for i, nm in enumerate(names)]),
                        f"{names[0]}..{names[-1]}")

    def cov2(self, start: int, suffix: str) -> np.ndarray:
        rr, rt, tt = (self.num(start + i, f"{nm}{suffix}", _COV)
                      for i, nm in enumerate(["r_rr", "r_rt", "r_tt"]))
        return self._pd(np.array([[rr, rt], [rt, tt]]), f"r_rr{suffix}..r_tt{suffix}")

    def _pd(self, C: np.ndarray, names: str) -> np.ndarray:
        try:
            np.linalg.cholesky(C)
        except np.linalg.LinAlgError:
            w = np.linalg.eigvalsh(C)
            raise self.error(f"fields {names}: the covariance is not positive definite "
                             f"(smallest eigenvalue {w[0]:.3g})") from None
        return C

    def _field(self, i: int, name: str) -> str:
        if i >= len(self.fields):
            raise self.error(f"record is missing field {name}")
        return self.fields[i]

    def count(self, n: int) -> None:
        """At most ``n`` fields (a missing one is named when it is read)."""
        if len(self.fields) > n:
            raise self.error(f"record has {len(self.fields)} fields, expected {n}")

    def lines(self, i: int) -> int:
        """A record's line count ``n``: 1 to :data:`MAX_SCAN_LINES`."""
        m = self.ident(i, "n", lo=1)
        if m > MAX_SCAN_LINES:
            raise self.error(f"field n = {m}: more lines than a scan can hold "
                             f"({MAX_SCAN_LINES})")
        return m


def read_graph(path: str | Path) -> tuple[GraphRecord, int, dict[int, np.ndarray],
                                          dict[int, np.ndarray]]:
    """Parse a graph file: ``(record, number of poses, pose estimates, line estimates)``.

    Every error is an :class:`InputError` naming the file, the line and the field: ids must be
    whole numbers >= 0, sigmas positive, covariances positive definite; the ODOM records must
    chain poses 1..N, every reference must be to a pose the graph has, lines must be numbered
    0..M-1 in the SCANs, and POSE/LINE estimates, when given, must cover every pose and line.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise InputError(f"{p}:{line}: not a text graph file (byte 0x{raw[exc.start]:02x} is "
                         "not UTF-8)") from None
    rec = GraphRecord()
    poses: dict[int, np.ndarray] = {}
    lines: dict[int, np.ndarray] = {}
    first_seen: dict[int, tuple[int, np.ndarray]] = {}
    refs: list[tuple[_Fields, int]] = []  # (record, pose id) to check at the end
    odom_at: dict[int, _Fields] = {}
    seen_at: dict[str, dict[int, _Fields]] = {"POSE": {}, "LINE": {}}
    line_seen_at: dict[int, _Fields] = {}
    prior_at: _Fields | None = None
    scan_cov_at: dict[int, tuple[_Fields, int]] = {}
    circle_prior_at: dict[int, _Fields] = {}
    circle_refs: list[tuple[_Fields, int]] = []  # (record, circle id) to check at the end
    rows = text.splitlines()
    if not rows or rows[0].strip() != HEADER:
        raise InputError(f"{p}:1: expected the header {HEADER!r}")
    for n, raw_line in enumerate(rows[1:], start=2):
        s = raw_line.split("#", 1)[0].split()
        if not s:
            continue
        kind, f = s[0], s[1:]
        rd = _Fields(p, n, kind, f)
        if kind == "PRIOR":
            if rd.ident(0, "k") != 0:
                raise rd.error("must be on pose 0")
            if prior_at is not None:
                raise rd.error(f"is a second PRIOR (the first is on line {prior_at.lineno})")
            rd.count(10)
            prior_at = rd
            rec.prior = (np.array([rd.num(i, nm) for i, nm in enumerate(["x", "y", "psi"], 1)]),
                         rd.cov3(4))
        elif kind == "ODOM":
            k = rd.ident(0, "k", lo=1)
            if k in odom_at:
                raise rd.error(f"pose {k} already has an ODOM record (line {odom_at[k].lineno})")
            rd.count(10)
            odom_at[k] = rd
            u = np.array([rd.num(i, nm) for i, nm in enumerate(["dx", "dy", "dpsi"], 1)])
            rec.odometry.append((k, u, rd.cov3(4)))
        elif kind == "HEADING":
            rd.count(3)
            k = rd.ident(0, "k")
            sigma = rd.positive(2, "sigma")
            if not DATA_LIMITS["std_min"] <= sigma <= DATA_LIMITS["std_angle"]:
                raise rd.error(f"field sigma = {sigma:g} is outside [{DATA_LIMITS['std_min']:g}, "
                               f"{DATA_LIMITS['std_angle']:g}] rad")
            rec.headings.append((k, rd.num(1, "psi"), sigma))
            refs.append((rd, k))
        elif kind == "SCAN":
            k, m = rd.ident(0, "k"), rd.lines(1)  # the writer never writes empty scans
            rd.count(2 + 6 * m)
            ids, z, R = [], [], []
            for o in range(m):
                b = 2 + 6 * o
                j = rd.ident(b, f"j_{o + 1}")
                if j in ids:
                    raise rd.error(f"field j_{o + 1}: line {j} is observed twice in one scan")
                ids.append(j)
                z.append([rd.num(b + 1, f"rho_{o + 1}"), rd.num(b + 2, f"theta_{o + 1}")])
                R.append(rd.cov2(b + 3, f"_{o + 1}"))
                line_seen_at.setdefault(j, rd)
            rec.scans.append((k, ids, np.array(z).reshape(-1, 2), np.array(R).reshape(-1, 2, 2)))
            refs.append((rd, k))
            for j, zi in zip(ids, z, strict=True):
                first_seen.setdefault(j, (k, np.array(zi)))
        elif kind == "SCAN_COV":
            k, m = rd.ident(0, "k"), rd.lines(1)
            if k in scan_cov_at:
                raise rd.error(f"pose {k} already has a SCAN_COV record (line "
                               f"{scan_cov_at[k][0].lineno})")
            d = 2 * m
            need = 2 + d * (d + 1) // 2
            if len(f) < need:  # named before the d x d matrix is allocated
                raise rd.error(f"record is missing field {_tri_name(d, len(f) - 2)}")
            rd.count(need)
            iu = np.triu_indices(d)
            C = np.zeros((d, d))
            C[iu] = [rd.num(2 + i, f"c_{a + 1}_{b + 1}", _COV)
                     for i, (a, b) in enumerate(zip(*iu, strict=True))]
            C = C + np.triu(C, 1).T
            rec.scan_covs[k] = rd._pd(C, f"c_1_1..c_{d}_{d}")
            scan_cov_at[k] = (rd, m)
        elif kind in ("POSE", "LINE"):
            idx = rd.ident(0, "k" if kind == "POSE" else "j")
            names = ["x", "y", "psi"] if kind == "POSE" else ["rho", "theta"]
            rd.count(1 + len(names))
            if idx in seen_at[kind]:
                raise rd.error(f"{idx} is given twice (also on line "
                               f"{seen_at[kind][idx].lineno})")
            seen_at[kind][idx] = rd
            (poses if kind == "POSE" else lines)[idx] = np.array(
                [rd.num(i, nm) for i, nm in enumerate(names, 1)])
        elif kind == "CIRCLE_PRIOR":
            c = rd.ident(0, "c")
            if c in circle_prior_at:
                raise rd.error(f"circle {c} already has a prior (line "
                               f"{circle_prior_at[c].lineno})")
            rd.count(10)
            mean = np.array([rd.num(1, "cx"), rd.num(2, "cy"), rd.positive(3, "r")])
            rec.circle_priors.append((c, mean, rd.cov3(4, _TRI3_CIRCLE)))
            circle_prior_at[c] = rd
        elif kind == "CIRCLE_SCAN":
            k, c, m = rd.ident(0, "k"), rd.ident(1, "c"), rd.lines(2)
            rd.count(3 + 7 * m)
            mid, z, R = [], [], []
            for o in range(m):
                b = 3 + 7 * o
                mid.append([rd.num(b, f"mx_{o + 1}"), rd.num(b + 1, f"my_{o + 1}")])
                z.append([rd.num(b + 2, f"rho_{o + 1}"), rd.num(b + 3, f"theta_{o + 1}")])
                R.append(rd.cov2(b + 4, f"_{o + 1}"))
            rec.circle_obs.append((k, c, np.array(z), np.array(R), np.array(mid)))
            refs.append((rd, k))
            circle_refs.append((rd, c))
        elif kind == "CIRCLE":
            c = rd.ident(0, "c")
            rd.count(4)
            if c in rec.circle_estimates:
                raise rd.error(f"{c} is given twice")
            rec.circle_estimates[c] = np.array([rd.num(1, "cx"), rd.num(2, "cy"),
                                                rd.positive(3, "r")])
            circle_refs.append((rd, c))
        else:
            raise InputError(f"{p}:{n}: unknown record type {kind!r}")
    if rec.prior is None:
        raise InputError(f"{p}: no PRIOR record (the graph needs an anchored first pose)")
    scan_sizes = {k: len(ids) for k, ids, _, _ in rec.scans}
    n_scans = Counter(k for k, _, _, _ in rec.scans)
    for k, (rd, m) in scan_cov_at.items():
        if n_scans.get(k, 0) > 1:
            raise rd.error(f"field k: pose {k} has {n_scans[k]} SCAN records; a joint "
                           "covariance needs exactly one")
        if k not in scan_sizes:
            raise rd.error(f"field k: pose {k} has no SCAN record for this joint covariance")
        if m != scan_sizes[k]:
            raise rd.error(f"field n = {m}: the SCAN at pose {k} has {scan_sizes[k]} lines")
    n_poses = len(odom_at) + 1
    for k in range(1, n_poses):
        if k not in odom_at:
            late = min(j for j in odom_at if j >= n_poses)
            raise odom_at[late].error(f"field k: pose {late} without an ODOM record for pose "
                                      f"{k} (ODOM records must chain poses 1..N without gaps)")
    for rd, k in refs + [(r, k) for k, r in seen_at["POSE"].items()]:
        if k >= n_poses:
            raise rd.error(f"references pose {k}, which the graph does not have (field k; "
                           f"poses 0..{n_poses - 1})")
    n_lines = len(first_seen)
    for j, rd in sorted(line_seen_at.items()):
        if j >= n_lines:
            missing = min(set(range(n_lines)) - set(first_seen))
            raise rd.error(f"references line {j} but no SCAN observes line {missing} (lines "
                           f"must be numbered 0..M-1)")
    for j, rd in seen_at["LINE"].items():
        if j not in first_seen:
            raise rd.error(f"field j: line {j} is in no SCAN (nothing constrains it)")
    if poses or lines:  # estimates must be complete: a partial set cannot initialise a solve
        if len(poses) != n_poses:
            k = min(set(range(n_poses)) - set(poses))
            raise InputError(f"{p}: pose {k} has no POSE estimate (give POSE and LINE records "
                             "for every pose and line, or none)")
        if set(lines) != set(first_seen):
            j = min(set(first_seen) - set(lines))
            raise line_seen_at[j].error(f"observes line {j}, which has no LINE estimate (give "
                                        "POSE and LINE records for every pose and line, or none)")
    for c, rd in circle_prior_at.items():
        if c >= len(circle_prior_at):
            raise rd.error(f"field c: circle {c}, but circles must be numbered "
                           f"0..{len(circle_prior_at) - 1}")
    for rd, c in circle_refs:
        if c not in circle_prior_at:
            raise rd.error(f"field c: circle {c} has no CIRCLE_PRIOR record")
    rec.first_seen = first_seen
    return rec, n_poses, poses, lines
