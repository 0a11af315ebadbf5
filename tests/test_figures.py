"""Figure content, checked structurally (not pixels): legends off the axes, a unit on every
physical axis and colour bar, and back-ends with equal series drawn distinguishably."""

from __future__ import annotations

import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import linesam.report.attention as A
import linesam.report.figures as F

# Labels of quantities without a physical unit (indices, counts named as such, chi-square
# statistics); every other label must end in a unit in parentheses, e.g. "ρ (m)".
DIMENSIONLESS = {"Steps", "Landmark index", "pose NEES", "NIS / dof", "average NEES", "policy"}
UNIT = re.compile(r"\([^()]+\)\s*$")


@pytest.fixture
def captured(monkeypatch):
    """The figures the drawing functions hand to ``save_figure`` (drawn, not closed)."""
    figs: list = []

    def keep(fig, path, dpi=120):
        fig.canvas.draw()
        figs.append(fig)

    monkeypatch.setattr(F, "save_figure", keep)
    monkeypatch.setattr(A, "save_figure", keep)
    yield figs
    for f in figs:
        plt.close(f)


def check_rules(fig) -> None:
    """Legends outside every axes; every shown axis has a label, with a unit where physical."""
    r = fig.canvas.get_renderer()
    boxes = [ax.get_window_extent(r) for ax in fig.axes]
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + fig.legends
    for leg in legends:
        lb = leg.get_window_extent(r)
        for ab in boxes:
            assert not lb.overlaps(ab), f"legend {lb} on axes {ab}"
    for ax in fig.axes:
        labels = [ax.get_ylabel()]
        if any(t.get_visible() and t.get_text() for t in ax.get_xticklabels()):
            labels.append(ax.get_xlabel())
        for lab in labels:
            assert lab, f"unlabelled axis in {ax.get_title()!r}"
            assert "[" not in lab
            assert lab in DIMENSIONLESS or UNIT.search(lab), f"no unit in {lab!r}"


def curves(ax) -> dict[str, tuple]:
    """(line style, marker, marker offset) of each labelled curve."""
    return {ln.get_label(): (ln.get_linestyle(), ln.get_marker(), str(ln.get_markevery()))
            for ln in ax.get_lines() if not ln.get_label().startswith("_")}


@pytest.fixture(scope="module")
def slam_run():
    from linesam.datasets.arena import make_arena
    from linesam.evaluation.experiment import ExperimentConfig, run_condition

    cfg = ExperimentConfig.from_mapping({"arena": {"path": {"steps": 25}}}, "slam")
    cond = next(iter(cfg.conditions))
    sc = make_arena(cfg.arena_for(cond), np.random.SeedSequence(0))
    return run_condition(sc, ["kf", "phd", "dr", "ekf", "ukf", "isam2", "batch"], cfg)


@pytest.fixture(scope="module")
def cluttered_run():
    """The mapping preset's heavy noise and clutter: maps with ghosts and duplicates."""
    from linesam.datasets.arena import make_arena
    from linesam.evaluation.experiment import ExperimentConfig, run_condition

    cfg = ExperimentConfig.from_mapping({"arena": {"path": {"steps": 30}}}, "mapping")
    sc = make_arena(cfg.arena_for("heavy_noise"), np.random.SeedSequence(3))
    return run_condition(sc, ["kf", "phd"], cfg)


def visible_axes(fig) -> list:
    return [ax for ax in fig.axes if ax.get_visible()]


def legend_labels(fig) -> list[str]:
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + fig.legends
    return [t.get_text() for leg in legends for t in leg.get_texts()]


def test_run_figures_keep_the_rules(slam_run, captured):
    from matplotlib.patches import Polygon, Rectangle

    from linesam.metrics.trajectory import chi2_bounds

    F.parameter_space(slam_run, "p.png", "Parameter space")
    F.visibility_map(slam_run, "v.png")
    F.rmse_per_step(slam_run, "r.png")
    F.final_maps(slam_run, "a.png", "Final maps")
    F.trajectories(slam_run, "t.png")
    F.error_over_time(slam_run, "e.png")
    F.nees_over_time(slam_run, "n.png", chi2_bounds(3))
    assert len(captured) == 7
    for fig in captured:
        check_rules(fig)
    # batch's online estimates are iSAM2's: the same series, drawn with other styles
    err = captured[5].axes[0]
    y = {ln.get_label(): ln.get_ydata() for ln in err.get_lines()}
    np.testing.assert_allclose(y["batch"], y["isam2"], rtol=1e-6, atol=1e-9)
    for ax in (err, *captured[6].axes[:1]):
        c = curves(ax)
        assert c["batch"] != c["isam2"] and c["ekf"] != c["ukf"]
        assert c["batch"][0] != c["isam2"][0]  # line style differs, not only the markers
    # the parameter space compares final maps with final maps, and says what PHD's area is
    coll = {c.get_label(): c for c in captured[0].axes[0].collections}
    assert coll["BATCH (final)"].get_sizes()[0] != coll["ISAM2 (final)"].get_sizes()[0]
    assert "PHD (final; marker area ∝ weight)" in coll and "DR (final)" not in coll
    phd = slam_run.backends["phd"].estimates[-1].map
    assert len(coll["PHD (final; marker area ∝ weight)"].get_offsets()) == len(phd)
    assert not any("all steps" in k and "Measurement" not in k for k in coll)
    # trajectories: one panel per pose back-end but dr, each with truth and dead reckoning
    traj = captured[4]
    panels = visible_axes(traj)
    assert [ax.get_title() for ax in panels] == ["ekf", "ukf", "isam2", "batch"]
    dr = np.array([e.pose for e in slam_run.backends["dr"].estimates])
    for ax, name in zip(panels, ("ekf", "ukf", "isam2", "batch"), strict=True):
        by = {ln.get_label(): ln for ln in ax.get_lines()}
        assert {"truth", "dead reckoning (dr)", "online estimate"} <= set(by)
        np.testing.assert_allclose(by["dead reckoning (dr)"].get_xdata(), dr[:, 0])
        est = np.array([e.pose for e in slam_run.backends[name].estimates])
        np.testing.assert_allclose(by["online estimate"].get_ydata(), est[:, 1])
        assert ("final (smoothed) trajectory" in by) == (name in ("isam2", "batch"))
    # the NEES and NIS bounds are labelled bands, not lines a back-end's curve could have
    nees_ax, nis_ax = captured[6].axes[:2]
    labels = legend_labels(captured[6])
    assert "95 % bounds, χ²(3)" in labels
    assert {"95 % bounds, χ²(2) / 2", "95 % bounds, χ²(6) / 6"} <= set(labels)
    for ax, n_bands in ((nees_ax, 1), (nis_ax, 2)):
        bands = [p for p in ax.patches if isinstance(p, Polygon | Rectangle)
                 and not p.get_label().startswith("_")]
        assert len(bands) == n_bands
        assert all(ln.get_color() != "k" for ln in ax.get_lines())
    lo, hi = chi2_bounds(3)
    ext = nees_ax.patches[0].get_extents().transformed(nees_ax.transData.inverted())
    assert ext.y0 == pytest.approx(lo, rel=1e-6) and ext.y1 == pytest.approx(hi, rel=1e-6)


def test_final_maps_draw_observed_segments_and_mark_ghosts(cluttered_run, captured):
    from linesam.metrics.maps import DUPLICATE, GHOST, LANDMARK

    F.final_maps(cluttered_run, "m.png", "Final maps")
    fig = captured[0]
    check_rules(fig)
    panels = visible_axes(fig)
    assert len(panels) == 2  # kf and phd, one panel each
    ghosts_drawn = 0
    for ax, name in zip(panels, ("kf", "phd"), strict=True):
        br = cluttered_run.backends[name]
        m, status = br.estimates[-1].map, br.final_status
        assert len(status) == len(m)
        s = br.summary
        assert status.count(GHOST) == s["final_spurious"]
        assert status.count(DUPLICATE) == s["final_duplicates"]
        assert status.count(LANDMARK) == s["final_found"]
        assert ax.get_title().startswith(f"{name}: {len(m)} lines")
        assert f"{s['final_duplicates']} duplicates, {s['final_spurious']} ghosts" in \
            ax.get_title()
        drawn = {kind: [ln.get_xydata() for ln in ax.get_lines()
                        if ln.get_color() == F.STATUS_STYLE[kind]["color"]]
                 for kind in F.STATUS_STYLE}
        for kind in F.STATUS_STYLE:
            ext = [e for e, k in zip(m.extents, status, strict=True)
                   if k == kind and np.all(np.isfinite(e))]
            assert len(drawn[kind]) == len(ext), (name, kind)
            for seg, e in zip(drawn[kind], ext, strict=True):  # the observed segment itself
                np.testing.assert_allclose(seg, e)
        ghosts_drawn += len(drawn[GHOST])
        # lines without an observed extent are ghosts, drawn whole in their own faint style
        whole = [ln for ln in ax.get_lines() if ln.get_color() == F.NO_EXTENT_STYLE["color"]]
        no_ext = [k for e, k in zip(m.extents, status, strict=True)
                  if not np.all(np.isfinite(e))]
        assert len(whole) == len(no_ext) and set(no_ext) <= {GHOST}
    assert ghosts_drawn > 0  # the case shows ghosts
    labels = legend_labels(fig)
    assert "ghost (represents no landmark)" in labels and "true walls" in labels
    styles = {(v["color"], str(v["ls"])) for v in F.STATUS_STYLE.values()}
    assert len(styles) == 3  # three statuses, three looks


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 7), st.integers(1, 5), st.data())
def test_line_status_partitions_the_map(n, n_lm, data):
    from linesam.metrics.maps import DUPLICATE, GHOST, LANDMARK, line_status

    rep = np.array(data.draw(st.lists(st.lists(st.booleans(), min_size=n_lm, max_size=n_lm),
                                      min_size=n, max_size=n)), dtype=bool).reshape(n, n_lm)
    D = np.array(data.draw(st.lists(st.floats(0, 5), min_size=n * n_lm,
                                    max_size=n * n_lm))).reshape(n, n_lm)
    status, j = line_status(rep, D)
    assert len(status) == n
    represented = {int(k) for k in j[j >= 0]}
    assert status.count(LANDMARK) == len(represented)  # found
    assert status.count(GHOST) == int((~rep.any(axis=1)).sum())
    assert status.count(LANDMARK) + status.count(DUPLICATE) + status.count(GHOST) == n
    for k in represented:  # the closest representing line stands for it, once
        idx = np.flatnonzero(j == k)
        best = [i for i in idx if status[i] == LANDMARK]
        assert len(best) == 1 and D[best[0], k] == D[idx, k].min()
        assert all(rep[i, k] and D[i, k] == D[i][rep[i]].min() for i in idx)


def test_seed_figures_keep_the_rules(captured):
    rng = np.random.default_rng(0)
    same = rng.uniform(0.1, 1.0, (4, 30))
    F.seeds_rmse({"kf": same, "phd": same.copy()}, "r.png", "RMSE")
    F.seeds_series({"isam2": same, "batch": same.copy()}, "e.png", "error",
                   "position error (m)")
    F.seeds_found({"kf": np.array([5, 5, 4, 6]), "phd": np.array([6, 6, 6, 3])}, 6, "f.png",
                  "found")
    for fig in captured:
        check_rules(fig)
    for fig, (a, b) in zip(captured[:2], (("KF mean", "PHD mean"), ("isam2", "batch")),
                           strict=True):
        c = curves(fig.axes[0])
        assert c[a][0] != c[b][0], (a, c)
    # each band of seeds has its legend entry, in its back-end's colour
    bands = {c.get_label(): c for c in captured[0].axes[0].collections}
    assert set(bands) == {"KF 10-90 % of seeds", "PHD 10-90 % of seeds"}
    assert set(bands) <= set(legend_labels(captured[0]))
    found_ax = captured[2].axes[0]
    for ticks in (found_ax.get_xticks(), found_ax.get_yticks()):
        assert np.all(ticks == np.round(ticks)), ticks


def test_attention_figures_keep_the_rules(captured):
    per_seed = {p: [{"ate_m": 0.1 * k + i, "walls_found": k % 3} for k in range(6)]
                for i, p in enumerate(("fixed", "sweep", "salience"))}
    A.fig_distribution(per_seed, "ate_m", "ATE (position)", "m", "d.png")
    A.fig_distribution(per_seed, "walls_found", "walls found", "", "w.png")
    seed_res = {p: {"pans_deg": list(np.linspace(-90, 90, 20)), "modes": ["scan"] + ["pan"] * 19}
                for p in ("sweep", "salience")}
    A.fig_pans(seed_res, ["sweep", "salience"], "pans.png", 0)
    for fig in captured:
        check_rules(fig)
    assert captured[0].axes[0].get_ylabel() == "ATE (position) (m)"
    dots = [ln for ln in captured[0].axes[0].get_lines() if ln.get_marker() == "o"]
    assert len(dots) == 3 and all(d.get_markersize() >= 5 for d in dots)
    walls = captured[1].axes[0].get_yticks()
    assert np.all(walls == np.round(walls))


def test_tables_show_duplicates_and_drop_columns_without_values():
    from linesam.report.outputs import stats_report
    from linesam.report.tables import COLUMNS, table

    sums = {"kf": {"final_found": 5, "final_spurious": 0, "final_duplicates": 6,
                   "final_lines": 11, "final_ospa": None},
            "phd": {"final_found": 4, "final_spurious": 1, "final_duplicates": 0,
                    "final_lines": 5, "final_ospa": None}}
    md = table(sums, COLUMNS)
    head = [c.strip() for c in md.splitlines()[0].strip("|").split("|")]
    assert head == ["back-end", "landmarks found", "ghosts (final)", "duplicates (final)",
                    "map lines (final)"]  # OSPA has no value: dropped
    assert "| kf | 5 | 0 | 6 | 11 |" in md  # 11 lines = 5 found + 6 duplicates + 0 ghosts

    def stat(m, ci=True):
        return {"mean": m, "std": 0.1, "min": m, "max": m, "n": 3,
                "ci95": [m - 0.5, m + 0.5] if ci else None}

    agg = {"n_seeds": 3, "conditions": {"low_noise": {
        b: {"mean_rmse_dh": stat(0.2), "final_found": stat(5.0), "final_spurious": stat(0.0),
            "final_duplicates": stat(6.0 - k, ci=False), "final_ospa": stat(0.4),
            "ate_pos_m": None} for k, b in enumerate(("kf", "phd"))}},
        "paired": {"low_noise": {"kf vs phd": {"final_spurious": {
            "median_diff": -1.0, "a_smaller": 2, "b_smaller": 0, "ties": 1, "wilcoxon_W": 0.0,
            "p_value": 0.5, "rank_biserial": -1.0}}}}}
    text = stats_report(agg)
    head = next(ln for ln in text.splitlines() if ln.startswith("| back-end"))
    cols = [c.strip() for c in head.strip("|").split("|")]
    assert cols == ["back-end", "mean RMSE d_h (m)", "landmarks found", "ghosts (final)",
                    "duplicates (final)", "OSPA final (m)"]  # no ATE: nothing had one
    assert "mean_rmse_dh" not in text and "ate_pos_m" not in text and "n/a" not in text
    assert "| kf | 0.200 [-0.300, 0.700] | 5.000 [4.500, 5.500] | 0.000 [-0.500, 0.500] | " \
           "6.000 | 0.400 [-0.100, 0.900] |" in text
    assert "| kf vs phd | ghosts (final) | -1.000 |" in text
