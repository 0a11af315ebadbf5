"""Map metrics against ground truth: ``d_h`` association, RMSE, landmark counts, OSPA.

Every estimated line is associated with the ground-truth landmark closest to it in ``d_h``
(for an arc: its closest tangent). Definitions used in every report:

* ``rmse_dh``: ``sqrt(mean_i d_h(l_i, closest truth)^2)`` over all estimated lines ``l_i``
  (ghost lines included, as in the thesis; NaN for an empty map);
* a line *represents* a landmark when it is close **and** where the landmark is: ``d_h`` at
  most ``match_threshold`` [m] and its observed extent overlaps the landmark's (a wall: the
  extent projected on the wall overlaps the wall segment, within ``overlap_tolerance`` [m];
  the arc: the tangent point of the line's closest tangent projects inside the extent, within
  the same tolerance). So a clutter line that merely lies near the arc's family of tangents
  (or on the infinite extension of a wall) represents nothing. A line without an observed
  extent (NaN) was never supported by measured points and represents nothing (every back-end
  reports its lines' extents, :class:`~linesam.backends.base.MapEstimate`);
* ``found``: landmarks represented by at least one line; ``spurious`` (ghosts): lines that
  represent no landmark; ``duplicates``: representing lines beyond the first per landmark (the
  closest in d_h represents it, the others are its duplicates), so ``n_lines = found +
  duplicates + spurious``; :func:`line_status` labels each line with one of the three;
  ``missed_seen``: landmarks measured at least once so far but not represented now;
* ``ospa``: OSPA distance (Schuhmacher et al., 2008) of order ``p`` with cut-off ``c`` between the
  estimated lines and the landmarks seen so far, base distance ``d_h`` to the landmark.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from numpy.typing import NDArray

from linesam.config import ConfigSection, Range
from linesam.geometry.lines import normal, project_to_line
from linesam.steps import GroundTruth


@dataclass(frozen=True)
class EvaluationConfig(ConfigSection):
    """``h_deg``: angular scale of d_h [deg]; ``match_threshold`` [m]; OSPA ``ospa_cutoff`` [m]
    and ``ospa_order``; ``local_dh``: measure d_h to a wall at the wall's midpoint (for maps
    far from their origin, where a small angle error is a large rho error);
    ``overlap_tolerance`` [m]: slack of the extent overlap test (module docstring)."""

    h_deg: Annotated[float, Range(1e-3, 180.0)] = 10.0
    match_threshold: Annotated[float, Range(1e-6, 1e3)] = 1.0
    overlap_tolerance: Annotated[float, Range(0.0, 1e3)] = 0.5
    ospa_cutoff: Annotated[float, Range(1e-6, 1e3)] = 2.0
    ospa_order: Annotated[float, Range(1.0, 100.0)] = 2.0
    local_dh: bool = False

    @property
    def h(self) -> float:
        return float(np.deg2rad(self.h_deg))


def associate(lines: NDArray, truth: GroundTruth, h: float, local: bool = False
              ) -> tuple[NDArray, NDArray, NDArray]:
    """Closest landmark (index into ``truth.landmarks``) and its d_h for each line, plus the full
    (N, L) distance matrix (``local``: d_h at each wall's midpoint)."""
    D = truth.distance_matrix(lines, h, local)
    if D.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0), D
    j = np.argmin(D, axis=1)
    return j, D[np.arange(len(j)), j], D


def overlaps(lines: NDArray, extents: NDArray, truth: GroundTruth, tol: float, h: float
             ) -> NDArray[np.bool_]:
    """(N, L): whether each map line's observed extent overlaps each landmark (module
    docstring). ``lines`` (N, 2) and ``extents`` (N, 2, 2) end points in the map frame, NaN
    where unknown (a line of unknown extent overlaps nothing); ``tol`` [m], ``h`` [rad]: the
    overlap tolerance and d_h's angular scale (for the arc's closest tangent)."""
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    n = len(lines)
    ext = np.asarray(extents, dtype=float).reshape(n, 2, 2)
    known = np.all(np.isfinite(ext), axis=(1, 2))
    out = np.zeros((n, len(truth.landmarks)), dtype=bool)
    if n == 0:
        return out
    for j, lm in enumerate(truth.landmarks):
        if lm.arc is not None:
            tan, _ = lm.arc.closest_tangent(lines, h)
            c = np.asarray(lm.arc.centre, dtype=float)
            nt = normal(tan[:, 1])
            tpoint = c + (tan[:, :1] - nt @ c[:, None]) * nt  # foot of the centre on a tangent
            s_t = project_to_line(lines, tpoint)
            s_e = project_to_line(lines[:, None, :], ext)  # (N, 2)
            ok = (s_t >= s_e.min(axis=1) - tol) & (s_t <= s_e.max(axis=1) + tol)
        else:
            a, b = lm.segment
            length = float(np.hypot(*(b - a)))
            u = (b - a) / length
            t = (ext - a) @ u  # (N, 2) extent end points along the wall, from its start
            ok = (t.max(axis=1) >= -tol) & (t.min(axis=1) <= length + tol)
        out[:, j] = known & ok
    return out


def ospa(D: NDArray, cutoff: float, order: float) -> float:
    """OSPA from a distance matrix ``D`` (estimates x truths); 0 when both sets are empty."""
    m, n = D.shape
    if m == 0 and n == 0:
        return 0.0
    if m == 0 or n == 0:
        return float(cutoff)
    # imported here: scipy.optimize takes ~1 s to load, too long for every CLI start
    from scipy.optimize import linear_sum_assignment

    Dc = np.minimum(D, cutoff) ** order
    r, c = linear_sum_assignment(Dc)
    total = Dc[r, c].sum() + cutoff**order * abs(m - n)
    return float((total / max(m, n)) ** (1.0 / order))


#: :func:`line_status` labels: the line represents a landmark (the closest such line), another
#: line represents the same landmark more closely, or the line represents none
LANDMARK, DUPLICATE, GHOST = "landmark", "duplicate", "ghost"


def line_status(rep_mat: NDArray[np.bool_], D: NDArray) -> tuple[tuple[str, ...], NDArray]:
    """Per line, :data:`LANDMARK`, :data:`DUPLICATE` or :data:`GHOST` from the (N, L)
    representation matrix ``rep_mat`` and the d_h matrix ``D`` [m]; plus, per line, the index
    of the landmark it stands for (the closest it represents; -1 for a ghost)."""
    n = rep_mat.shape[0]
    good = rep_mat.any(axis=1)
    j_rep = np.where(good, np.argmin(np.where(rep_mat, D, np.inf), axis=1), -1)
    status = [GHOST] * n
    for k in np.unique(j_rep[good]):
        idx = np.flatnonzero(j_rep == k)
        best = idx[np.argmin(D[idx, k])]
        for i in idx:
            status[i] = LANDMARK if i == best else DUPLICATE
    return tuple(status), j_rep


@dataclass(frozen=True)
class MapScore:
    """Scores of one map estimate at one step (see the module docstring)."""

    rmse_dh: float
    n_lines: int
    found: int
    spurious: int
    duplicates: int
    missed_seen: int
    ospa: float
    represented: tuple[int, ...]  # 1-based landmark numbers represented in the map
    rmse_by_landmark: dict[int, float]  # RMSE d_h of the lines associated with each landmark
    status: tuple[str, ...] = ()  # per line: LANDMARK, DUPLICATE or GHOST (not in to_dict)

    def to_dict(self) -> dict:
        return {
            "rmse_dh": None if np.isnan(self.rmse_dh) else float(self.rmse_dh),
            "n_lines": self.n_lines, "found": self.found, "spurious": self.spurious,
            "duplicates": self.duplicates, "missed_seen": self.missed_seen,
            "ospa": None if np.isnan(self.ospa) else float(self.ospa),
            "represented": list(self.represented),
            "rmse_by_landmark": {str(k): v for k, v in self.rmse_by_landmark.items()},
        }


def score_map(
    lines: NDArray, truth: GroundTruth, seen: set[int], cfg: EvaluationConfig, extents: NDArray
) -> MapScore:
    """Score map ``lines`` (N, 2) with their observed ``extents`` (N, 2, 2) map-frame end
    points (NaN if unknown: the line represents nothing) given the 1-based landmark numbers
    ``seen`` so far (module docstring).

    Without ground-truth landmarks (real data) only ``n_lines`` is meaningful; the scores are
    NaN / 0."""
    if not truth.landmarks:
        return MapScore(float("nan"), len(np.reshape(lines, (-1, 2))), 0, 0, 0, 0,
                        float("nan"), (), {})
    j, d, D = associate(lines, truth, cfg.h, cfg.local_dh)
    numbers = np.array([lm.index for lm in truth.landmarks])
    rmse = float(np.sqrt(np.mean(d**2))) if len(d) else float("nan")
    rep_mat = (D <= cfg.match_threshold) & overlaps(lines, extents, truth,
                                                     cfg.overlap_tolerance, cfg.h)
    # a representing line stands for the closest landmark it represents
    status, j_rep = line_status(rep_mat, D)
    good = j_rep >= 0
    rep = sorted({int(numbers[k]) for k in j_rep[good]})
    seen_cols = [i for i, num in enumerate(numbers) if int(num) in seen]
    return MapScore(
        rmse_dh=rmse,
        n_lines=len(d),
        found=len(rep),
        spurious=int((~good).sum()),
        duplicates=int(good.sum()) - len(rep),
        missed_seen=len(seen - set(rep)),
        ospa=ospa(D[:, seen_cols], cfg.ospa_cutoff, cfg.ospa_order),
        represented=tuple(rep),
        rmse_by_landmark={int(numbers[k]): float(np.sqrt(np.mean(d[j == k] ** 2)))
                          for k in np.unique(j)},
        status=status,
    )
