"""The marina report explains empty and failed maps in words."""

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
