"""The association table every back-end that associates reads (``[backends.NAME.association]``).

The SLAM back-ends extend it with their extent and curvature checks
(:class:`linesam.backends.slam_association.SLAMAssociationConfig`); the method is one of the
registered associators (:func:`linesam.association.base.available`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Self

from linesam.association import clutter
from linesam.association.base import available
from linesam.config import ConfigSection, Range, Tunable, check_range, keyed_error

#: the names of the registered associators, as the configuration's choices (the package
#: registers its associators before this module is imported)
Method = Literal[tuple(available())]  # type: ignore[valid-type]

#: M-of-N of the "clutter" method when ``confirm_hits`` / ``confirm_looks`` are 0, chosen on
#: the declared tuning seeds only (``linesam run --preset slam --backends dr,ekf --conditions
#: slam,slam_no_arc,slam_clutter,slam_heavy --steps 50``, ekf, the 10 seeds 100000-100009 both
#: candidates finished): 2 of 3 against 3 of 4, mean ATE slam 0.294 / 0.452 m, slam_no_arc
#: 0.324 / 0.367, slam_clutter 0.325 / 0.347, slam_heavy 0.548 / 0.586; ghosts slam_clutter
#: 0.8 / 0.2, slam_heavy 7.6 / 2.9. 3 of 4 holds new walls back too long (fewer walls found on
#: every condition); 2 of 3 is kept. No other number of the clutter model was tuned: p_detect,
#: p_detect_outside, the priors and gates are stated model values.
CLUTTER_CONFIRM = (2, 3)

#: ``(alpha, beta)`` of the track score's test (``tentative_rule = "score"``, the "clutter"
#: method's default rule), chosen on tuning seeds only (``linesam run --preset slam --backends
#: ekf,isam2 --conditions slam,slam_no_arc,slam_clutter,slam_heavy``, the seeds from 100000 on
#: that all three candidates finished, 100000-100006): alpha 0.1 / 0.01 / 0.01 with beta 0.01 /
#: 0.01 / 0.1, ekf mean ATE slam 0.318 / 0.463 / 0.463 m (M of N 2 of 3: 0.308), slam_no_arc
#: 0.305 / 0.355 / 0.355 (0.305), slam_clutter 0.275 / 0.353 / 0.353 (0.281), slam_heavy
#: 0.675 / 0.639 / 0.646 (0.529); ghosts slam_clutter 0.0 / 0.4 / 0.4 (1.0), slam_heavy 1.3 /
#: 0.9 / 1.0 (7.7). alpha 0.01 needs a third detection of most walls even without clutter.
CLUTTER_SCORE_RATES = (0.1, 0.01)


@dataclass(frozen=True)
class AssociationConfig(ConfigSection):
    """``gate_probability``: the chi-square gate of individual compatibility (2 dof; JCBB's
    joint gates, 2k dof for k pairs, use the same probability); ``new_landmark_probability``:
    beyond this gate of every landmark an unpaired measurement starts a landmark; ``method``:
    the associator, one of the registered names (``linesam.association.available()``: "gnn",
    global nearest neighbour; "nn", greedy; "jcbb", joint compatibility branch and bound;
    "clutter", the clutter-aware assignment with tentative lines of
    :mod:`linesam.association.clutter`).

    The clutter model (read by the "clutter" method; the tentative stage by every method whose rule
    holds lines back: the track score, or M of N with ``confirm_hits`` above 1): ``p_detect`` and
    ``p_detect_outside``, a landmark's detection probability in and out of the sonar's view
    (``min_visible_length`` [m] of its observed extent in the sector); ``clutter_intensity`` [1 / (m
    rad), per scan] or ``"estimate"`` (from the detections of dropped tentative lines, with a prior
    of ``clutter_prior_rate`` lines per scan worth ``clutter_prior_scans`` scans, over ``rho in [0,
    clutter_rho_max]`` [m], floored at ``min_clutter_intensity``); ``birth_intensity`` [1 / (m
    rad)]: of a measurement of a line not yet in the map. Tentative lines: confirmed at
    ``confirm_hits`` (M) detections within ``confirm_looks`` (N) looks, dropped otherwise or after
    ``tentative_max_unseen`` scans without a detection (``tentative_unseen_in_view``: only the
    scans in which the line was in view count, so with M of N a tentative line that stays out
    of view is never dropped; off by default); a detection is a measurement
    within the ``tentative_gate_probability`` gate (2 dof) of the line. 0 for M or N: the
    method's default, :data:`CLUTTER_CONFIRM` for "clutter" and 1 (no tentative stage) for the
    others.
    ``tentative_rule``: "auto" (the default) is "score" for "clutter" unless ``confirm_hits`` or
    ``confirm_looks`` is set, "m_of_n" otherwise; "score" replaces M of N by the track score's
    sequential test (:class:`~linesam.association.clutter.TrackScore`): confirmed at a score of
    ``log((1 - beta) / alpha)``, dropped ``log((1 - alpha) / beta)`` below its peak, with ``alpha =
    false_confirm_probability`` and ``beta = false_drop_probability`` (each in ``(0, 0.5]``).

    "clutter" is opt-in: on the evaluation seeds 1000-1049 (50 steps, every pose back-end) it
    cut the mean final ghost lines of ``slam_clutter`` from 63-79 to 1.3-1.4 and of
    ``slam_heavy`` from 39-73 to 7.2-8.3, but raised the mean ATE of ``slam`` by 0.023-0.029 m
    and of ``slam_no_arc`` by 0.023-0.027 m (a new line's first detection is held back, and
    one seen only once is never used), so the default stays "gnn". Those were M of N (2 of 3); with
    the track score (``docs/slam-clutter.toml``: every pose back-end, no held-back factors;
    docs/results-slam-clutter.md), scored once on 1000-1049: mean ATE ekf / isam2 final / batch
    final ``slam`` 0.295 / 0.251 / 0.245 m (gnn, docs/results-slam.md: ekf 0.269, isam2 final
    0.223), ``slam_no_arc`` 0.322 / 0.286 / 0.277, ``slam_clutter`` 0.305 / 0.255 / 0.257 (ghosts
    0.10-0.30, walls found 4.64-4.76, mean NEES 3.07-3.09), ``slam_heavy`` 0.476 / 0.437 / 0.438
    (dead reckoning 0.720; ghosts 0.44-0.86, walls found 4.24-4.34 of 5). It is worse than gnn on
    ``slam`` for every back-end: the default stays "gnn".
    """

    gate_probability: Annotated[float, Range(0.5, 1 - 1e-12), Tunable(0.9, 0.999, "log1m")] = 0.99
    new_landmark_probability: Annotated[float, Range(0.5, 1 - 1e-12),
                                        Tunable(0.999, 1 - 1e-6, "log1m")] = 0.9999
    method: Method = "gnn"
    p_detect: Annotated[float, Range(1e-6, 1 - 1e-9)] = clutter.P_DETECT
    p_detect_outside: Annotated[float, Range(0.0, 1 - 1e-9)] = clutter.P_DETECT_OUTSIDE
    min_visible_length: Annotated[float, Range(0.0, 1e3)] = 0.5  # m
    clutter_intensity: Annotated[float, Range(1e-12, 1e6)] | Literal["estimate"] = "estimate"
    clutter_rho_max: Annotated[float, Range(0.1, 1e4)] = 15.0  # m
    clutter_prior_rate: Annotated[float, Range(0.0, 1e4)] = 1.0  # lines per scan
    clutter_prior_scans: Annotated[float, Range(0.0, 1e6)] = 10.0
    min_clutter_intensity: Annotated[float, Range(1e-12, 1e6)] = 1e-4  # 1 / (m rad)
    birth_intensity: Annotated[float, Range(0.0, 1e6)] = clutter.BIRTH_INTENSITY
    confirm_hits: Annotated[int, Range(0, 1000)] = 0
    confirm_looks: Annotated[int, Range(0, 1000)] = 0
    tentative_max_unseen: Annotated[int, Range(1, 100000)] = 5
    #: off: measured on tuning seeds 100000-100029 (ekf / isam2, --config docs/slam-clutter.toml
    #: with it on; issue 25): slam_heavy walls +0.03 / +0.03, ATE/DR 0.689 -> 0.667 / 0.707 ->
    #: 0.684 (from 2 seeds); slam_clutter walls +0.07 / +0.07 but ghosts 0.27 -> 0.33 / 0.17 ->
    #: 0.20 and ATE/DR 0.440 -> 0.466 / 0.422 -> 0.444; slam walls +0.03 / +0.03, ATE/DR 0.409
    #: -> 0.408 / 0.404 -> 0.391
    tentative_unseen_in_view: bool = False
    tentative_gate_probability: Annotated[float, Range(0.5, 1 - 1e-12)] = 0.99
    tentative_rule: Literal["auto", "m_of_n", "score"] = "auto"
    false_confirm_probability: Annotated[float, Range(1e-12, 0.5)] = CLUTTER_SCORE_RATES[0]
    false_drop_probability: Annotated[float, Range(1e-12, 0.5)] = CLUTTER_SCORE_RATES[1]

    @classmethod
    def from_mapping(cls, data: Any = None, where: str = "") -> Self:
        # "estimate" is taken here; a number goes through the generic checks of the union's
        # first type (which takes no string)
        if not isinstance(data, dict) or data.get("clutter_intensity") != "estimate":
            return super().from_mapping(data, where)
        rest = {k: v for k, v in data.items() if k != "clutter_intensity"}
        return dataclasses.replace(super().from_mapping(rest, where),
                                   clutter_intensity="estimate")

    def validate(self, where: str) -> None:
        check_range(where, "new_landmark_probability", self.new_landmark_probability,
                    self.gate_probability, 1 - 1e-12)
        if self.tentative_rule == "score" and (self.confirm_hits or self.confirm_looks):
            key = "confirm_hits" if self.confirm_hits else "confirm_looks"
            raise keyed_error(f"{where}.{key}" if where else key,
                              f"{where + '.' if where else ''}{key} is M of N's; "
                              f"tentative_rule = \"score\" does not read it")
        m, n = self.confirm_rule_counts()
        if n < m:
            raise keyed_error(f"{where}.confirm_looks" if where else "confirm_looks",
                              f"{where + '.' if where else ''}confirm_looks = {n} must be at "
                              f"least confirm_hits = {m}")

    def confirm_rule_counts(self) -> tuple[int, int]:
        """``(M, N)`` of the tentative stage, the method's defaults filled in."""
        dm, dn = CLUTTER_CONFIRM if self.method == "clutter" else (1, 1)
        m = self.confirm_hits or dm
        return m, self.confirm_looks or max(dn, m)

    def confirm_rule(self) -> clutter.MOfN | clutter.TrackScore:
        """The tentative stage's rule: M of N, or the track score's test (``tentative_rule =
        "score"``, thresholds from ``false_confirm_probability`` and
        ``false_drop_probability``)."""
        if self.rule_name() == "score":
            return clutter.TrackScore.from_rates(self.false_confirm_probability,
                                                 self.false_drop_probability,
                                                 self.tentative_max_unseen,
                                                 self.tentative_unseen_in_view)
        m, n = self.confirm_rule_counts()
        return clutter.MOfN(m, n, self.tentative_max_unseen, self.tentative_unseen_in_view)

    def rule_name(self) -> str:
        """``tentative_rule`` with "auto" resolved (see the class docstring)."""
        if self.tentative_rule != "auto":
            return self.tentative_rule
        counts_set = self.confirm_hits or self.confirm_looks
        return "score" if self.method == "clutter" and not counts_set else "m_of_n"

    def tentative_stage(self) -> bool:
        """Whether new lines are held as tentative (the score rule, or M above 1)."""
        rule = self.confirm_rule()
        return isinstance(rule, clutter.TrackScore) or rule.hits > 1
