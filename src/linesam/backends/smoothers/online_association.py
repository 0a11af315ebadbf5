"""The online smoother's data association of one scan: a pure function of the smoother's
predicted state and the scan, :func:`associate_scan` (it changes nothing of the smoother; the
smoother starts the new lines and keeps the books, :meth:`_LineSmoother._associate
<linesam.backends.smoothers.online._LineSmoother._associate>`).

What it sees: the predicted pose (x, y, psi; map frame) and the *joint* marginal covariance of
that pose, the lines and the circles (rows and columns in that order: 3, 2 per line, 3 per
circle; the map frame), the lines ((n, 2) rho [m], theta [rad]), which of them may still take
a measurement, the circles ((nc, 3) centre and radius [m]) with their observed extents, and the
lines' observed extents (:class:`~linesam.backends.slam_association.Extents`). The scan: its
measured lines ``z`` (m, 2) and covariances ``R`` (m, 2, 2) in the vehicle frame, and the
segments they were fitted to (m, 2, 2), vehicle frame.

The gates, the extent and curvature checks and the assignment (GNN or JCBB) are the filters'
(:func:`~linesam.backends.slam_association.associate`, through a
:class:`~linesam.backends.line_ekf.LineEKF` on the smoother's joint marginal); with circles,
each circle's column is repeated once per measurement (a circle may take several tangents of
one scan) and joint compatibility is computed over the mixed (pose, lines, circles) state.

To swap in another association (``linesam.association``), replace this function: the
smoother needs only a :class:`ScanAssociation` back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linesam.backends.association import gate as chi2_gate
from linesam.backends.circle_map import BearingExtent, circle_compatibility
from linesam.backends.line_ekf import LineEKF, _blockdiag
from linesam.backends.slam_association import (
    AssociationConfig,
    Extents,
    associate,
    segments_to_map,
)


@dataclass(frozen=True)
class ScanAssociation:
    """The decision for each of the scan's ``m`` measurements.

    ``line`` (m,): the existing line it updates, -1 if none; ``circle`` (m,): the circle it
    updates, -1 if none; ``new`` (m,): it starts a new line (neither associated nor ambiguous;
    a measurement with none of the three is dropped); ``nis``: the normalised innovation squared
    of the associated pairs and its degrees of freedom (``(None, 0)`` if none); ``model_error``
    (m, 2, 2): the curvature model error of each measurement's line pairing, added to its
    factor's noise (zero where none); ``gated`` (m, n): within the association gate of each
    existing line (for :meth:`Extents.note_splits`)."""

    line: NDArray[np.int64]
    circle: NDArray[np.int64]
    new: NDArray[np.bool_]
    nis: tuple[float | None, int]
    model_error: NDArray[np.float64]
    gated: NDArray[np.bool_]


def associate_scan(pred: NDArray, P_pred: NDArray, z: NDArray, R: NDArray, segments: NDArray,
                   lines: NDArray, usable: NDArray, circles: NDArray,
                   circle_extent: BearingExtent, extents: Extents, cfg: AssociationConfig
                   ) -> ScanAssociation:
    """Associate the scan ``z``, ``R`` (its ``segments``) with the lines and circles at the
    predicted pose ``pred`` (see the module docstring). ``usable`` (n,): the lines that may take
    a measurement (not merged, not taken over by a circle, not marginalised). ``extents`` is
    read here and keeps this scan's observations for the smoother's
    :meth:`~Extents.note_splits` and :meth:`~Extents.extend`."""
    n = len(lines)
    nc = len(circles)  # circles are found after the association
    ekf = LineEKF(pred, P_pred[:3, :3])
    if n:
        ekf.x = np.concatenate([pred, lines.ravel()])
        Pl = P_pred[:3 + 2 * n, :3 + 2 * n]
        ekf.P = 0.5 * (Pl + Pl.T)
        inactive = [j for j in range(n) if not usable[j]]
    tol = cfg.extent_tolerance
    test = cfg.curvature_test()
    allowed = extents.allowed(lines, pred, segments, tol, z, R, test, float(P_pred[2, 2]))
    ekf.model_error = extents.model_error(lines, pred, z, segments, test)
    ekf.update_error = extents.rotation_error(lines, pred, z, segments, test)
    d2, parts = ekf.individual_compatibility(z, R)
    if n and inactive:
        d2[:, inactive] = np.inf  # marginalised lines can no longer take measurements
    if nc:
        cp = circle_compatibility(pred, P_pred, 3 + 2 * n, circles, z, R,
                                  segments.mean(axis=1))
        ok = circle_extent.allowed(circles, segments_to_map(pred, segments).mean(axis=1), tol)
        # a circle may take several measurements of one scan (the tangents of several
        # pieces of its wall) and the assignment one per column: each circle's column is
        # repeated once per measurement (column n + c m + r is circle c)
        m = len(z)
        d2 = np.hstack([d2, np.repeat(np.where(ok, cp.d2, np.inf), m, axis=1)])
        if allowed is not None:
            allowed = np.hstack([allowed, np.ones((m, nc * m), dtype=bool)])
        P_all = 0.5 * (P_pred + P_pred.T)

        def rows(pairs, with_update: bool):
            """Stacked innovation, Jacobian in (pose, lines, circles) and measurement
            covariance of mixed line / circle pairs."""
            H = np.zeros((2 * len(pairs), len(P_all)))
            nu, blocks = [], []
            for r, (i, j) in enumerate(pairs):
                if j < n:
                    nu.append(parts[0][i, j])
                    H[2 * r:2 * r + 2, :3] = parts[1][i, j]
                    H[2 * r:2 * r + 2, 3 + 2 * j:5 + 2 * j] = parts[2][i, j]
                    cov = (ekf.update_cov if with_update else ekf.pairs_cov)([(i, j)], R)
                    blocks.append(cov)
                else:
                    c = (j - n) // m
                    nu.append(cp.nu[i, c])
                    H[2 * r:2 * r + 2, :3] = cp.Jp[i, c]
                    o = 3 + 2 * n + 3 * c
                    H[2 * r:2 * r + 2, o:o + 3] = cp.Jc[i, c]
                    blocks.append(R[i])
            return np.concatenate(nu), H, _blockdiag(blocks)

        def joint(pairs) -> float:
            v, H, Rp = rows(pairs, False)
            try:
                return float(v @ np.linalg.solve(H @ P_all @ H.T + Rp, v))
            except np.linalg.LinAlgError:
                return np.inf
    else:
        def joint(pairs) -> float:
            return ekf.joint_d2(pairs, parts, R) if parts else 0.0
    assigned, new = associate(d2, joint, cfg, allowed, float(P_pred[2, 2]))
    pairs = [(i, int(j)) for i, j in enumerate(assigned) if j >= 0]
    nis: tuple[float | None, int] = (None, 0)
    if pairs and nc:
        nu, H, Rp = rows(pairs, True)
        nis = (float(nu @ np.linalg.solve(H @ P_all @ H.T + Rp, nu)), 2 * len(pairs))
    elif pairs:
        nu = np.concatenate([parts[0][i, j] for i, j in pairs])
        H = ekf._H(pairs, parts[1], parts[2])
        S = H @ ekf.P @ H.T + ekf.update_cov(pairs, R)
        nis = (float(nu @ np.linalg.solve(S, nu)), 2 * len(pairs))
    assigned = np.asarray(assigned, dtype=np.int64)
    line = np.where((assigned >= 0) & (assigned < n), assigned, -1)
    circle = np.where(assigned >= n, (assigned - n) // max(len(z), 1), -1)
    pairs = [(i, j) for i, j in pairs if j < n]
    model_error = np.zeros((len(z), 2, 2))  # of each pair, fixed in its factor
    if ekf.model_error is not None and pairs:
        i_, j_ = np.array(pairs).T
        model_error[i_] = ekf.model_error[i_, j_]
        if ekf.update_error is not None:  # the factor's noise; not the gate's
            model_error[i_] += ekf.update_error[i_, j_]
    return ScanAssociation(line, circle, (assigned < 0) & np.asarray(new, dtype=bool), nis,
                           model_error, d2[:, :n] <= chi2_gate(cfg.gate_probability, 2))
