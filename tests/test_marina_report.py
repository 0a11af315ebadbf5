"""The marina report: empty and failed maps explained in words, ghosts and duplicates in the
table, and the figures (final maps, trajectories, the scan) readable on their own."""

import pytest

from conftest import marina_logs_folder
from linesam.report.marina import map_explanations, report


def _rows(found, lines):
    return [{"step": k, "found": f, "n_lines": n, "time_s": 0.0}
            for k, (f, n) in enumerate(zip(found, lines, strict=True))]


def test_empty_and_failed_maps_are_explained():
    res = {"sonar": "simulated (SYNTHETIC walls)", "steps": 3, "mission_s": 3.0,
           "front_end": {"beams": 1, "returns": 1, "lines": 1, "seconds": 1.0,
                         "beams_per_s": 1.0, "real_time_factor": 1.0},
           "log_lines": {}, "backends": {
               "dr": {"summary": {"online_ate_raw_m": 3.0, "online_ate_aligned_m": 2.0},
                      "steps": _rows([0, 0, 0], [0, 0, 0])},
               "ekf": {"summary": {"online_ate_raw_m": 2.0, "online_ate_aligned_m": 2.5,
                                   "final_spurious": 7}, "steps": _rows([5, 9, 3], [6, 12, 20])},
               "kf": {"summary": {"final_found": 10, "final_spurious": 0, "final_lines": 10},
                      "steps": _rows([4, 8, 10], [4, 8, 10])},
               "phd": {"summary": {"final_found": 9, "final_spurious": 1, "final_lines": 10},
                       "steps": _rows([4, 8, 9], [4, 8, 10])},
               "phd_const_pd": {"summary": {"final_found": 0, "final_spurious": 0,
                                            "final_lines": 0},
                                "steps": _rows([2, 1, 0], [2, 1, 0])}}}
    ex = map_explanations(res)
    text = "\n".join(ex)
    assert any(e.startswith("dr: dead reckoning builds no map") for e in ex)
    assert "phd_const_pd: its final map has 0 lines (0 walls found, against 10 for the best " \
        "map), after at most 2 walls" in text and "constant p_D" in text
    assert "ekf: its final map has 20 lines (3 walls found, against 10 for the best map), " \
        "after at most 9 walls" in text
    assert not any(e.startswith(("kf:", "phd:")) for e in ex)  # healthy maps: no sentence
    # a map that keeps its few walls but finds less than half of the best one's has failed
    res["backends"]["phd_const_pd"]["steps"] = _rows([3, 4, 4], [3, 4, 4])
    res["backends"]["phd_const_pd"]["summary"]["final_found"] = 4
    assert any(e.startswith("phd_const_pd: its final map has 4 lines (4 walls found")
               for e in map_explanations(res))
    md = report(res, [])
    assert "Empty or failed maps:" in md and "90 % of the 10 that kf finds" in md
    assert "Not better than dead reckoning (aligned ATE 2.00 m): ekf." in md
    assert "Every SLAM back-end beats dead reckoning (raw ATE, 3.00 m)." in md


def test_report_counts_ghosts_and_duplicates_and_drops_empty_columns():
    res = {"sonar": "simulated (SYNTHETIC walls)", "steps": 3, "mission_s": 3.0,
           "front_end": {"beams": 1, "returns": 1, "lines": 1, "seconds": 1.0,
                         "beams_per_s": 1.0, "real_time_factor": 1.0},
           "log_lines": {}, "backends": {
               "ekf": {"summary": {"online_ate_raw_m": 2.0, "final_found": 30,
                                   "final_duplicates": 2, "final_spurious": 23,
                                   "final_lines": 55}, "steps": _rows([30], [55])},
               "kf": {"summary": {"final_found": 10, "final_duplicates": 1,
                                  "final_spurious": 0, "final_lines": 11},
                      "steps": _rows([10], [11])}}}
    md = report(res, [])
    head = next(ln for ln in md.splitlines() if ln.startswith("| back-end"))
    cols = [c.strip() for c in head.strip("|").split("|")]
    assert cols == ["back-end", "ATE raw (m)", "walls found", "duplicates", "ghosts",
                    "map lines"]  # no column without a value (NEES, aligned ATE, ...)
    assert "| ekf | 2.00 | 30 | 2 | 23 | 55 |" in md
    assert "| kf | n/a | 10 | 1 | 0 | 11 |" in md
    assert "Map lines = walls found + duplicates + ghosts" in md
    # without a wall map (recorded sonar) nothing is scored against walls
    res["sonar"] = "recorded"
    head = next(ln for ln in report(res, []).splitlines() if ln.startswith("| back-end"))
    assert "ghosts" not in head and "walls found" not in head and "map lines" in head


def test_scan_figure_title_clear_of_the_colour_bar(monkeypatch):
    import matplotlib.pyplot as plt
    import numpy as np

    import linesam.report.marina as M

    figs = []
    monkeypatch.setattr(M, "save_figure", lambda fig, path: figs.append(fig))
    rng = np.random.default_rng(0)
    M.scan_figure(40, rng.uniform(-20, 20, (200, 2)), rng.uniform(0, 255, 200),
                  np.array([[8.0, 0.3], [5.0, -1.2]]), "s.png")
    fig = figs[0]
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    title = fig._suptitle
    assert title is not None and "step 40" in title.get_text()
    ax, cbar = fig.axes
    assert ax.get_title() == "" and cbar.get_ylabel() == "echo intensity (counts, 0-255)"
    tb = title.get_window_extent(r)
    for a in (ax, cbar):
        assert not tb.overlaps(a.get_window_extent(r))
    assert tb.x0 >= 0 and tb.x1 <= fig.bbox.width  # not cut at the figure's edges
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["extracted lines", "vehicle"]
    assert not ax.get_legend().get_window_extent(r).overlaps(ax.get_window_extent(r))
    plt.close(fig)


_DATA = marina_logs_folder()


@pytest.mark.skipif(not (_DATA / "_040825_1735_DGPS.log").exists(),
                                  reason=f"the marina navigation logs are not at {_DATA}")
def test_marina_figures_show_every_final_map_and_dead_reckoning_in_each_panel(
        tmp_path, monkeypatch):
    from pathlib import Path

    import matplotlib.pyplot as plt
    import numpy as np

    import linesam.report.figures as F
    import linesam.report.marina as M
    from linesam.evaluation.marina import MarinaRunConfig, evaluate_marina

    figs: dict[str, object] = {}

    def keep(fig, path, dpi=120):
        fig.canvas.draw()
        figs[Path(path).name] = fig

    monkeypatch.setattr(M, "save_figure", keep)
    monkeypatch.setattr(F, "save_figure", keep)
    ev = evaluate_marina(None, _DATA, True, ["dr", "ekf", "kf"], tmp_path,
                         MarinaRunConfig.load(None), quiet=True, max_steps=25)
    listed = [f for f, _ in M.figures(ev.run, ev.front_end, ev.walls, tmp_path)]
    assert set(listed) == set(figs)
    assert {"fig_marina_final_maps.png", "fig_marina_walls_found.png"} <= set(listed)
    assert "fig_marina_maps.png" not in listed  # walls over time is named for what it is
    # final maps: one panel per back-end with a map, its lines' segments over the walls
    maps = figs["fig_marina_final_maps.png"]
    with_map = [b for b, br in ev.run.backends.items() if len(br.estimates[-1].map)]
    assert [ax.get_title().split(":")[0] for ax in maps.axes] == with_map
    assert "dr" not in with_map and "kf" in with_map
    for ax, name in zip(maps.axes, with_map, strict=True):
        m = ev.run.backends[name].estimates[-1].map
        segs = [ln for ln in ax.get_lines() if ln.get_color() in
                {v["color"] for v in F.STATUS_STYLE.values()}]
        assert len(segs) == int(np.all(np.isfinite(m.extents), axis=(1, 2)).sum())
        walls = [ln for ln in ax.get_lines() if ln.get_label() == "true walls"
                 or ln.get_color() == "0.72"]
        assert len(walls) == len(ev.walls)
    # trajectories: dead reckoning is in every panel, not a panel of its own
    traj = figs["fig_marina_trajectories.png"]
    assert [ax.get_title() for ax in traj.axes] == ["ekf"]
    labels = {ln.get_label() for ln in traj.axes[0].get_lines()}
    assert {"DGPS", "dead reckoning (dr)", "online estimate"} <= labels
    for f in figs.values():
        plt.close(f)
