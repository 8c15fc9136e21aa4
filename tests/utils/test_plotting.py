"""What the redrawn figures show (issue 23, Figs. 4, 5 and 7): read back from the matplotlib figures."""
from __future__ import annotations

import matplotlib.colors as mcolors
import numpy as np
import pytest

from safe_cce.utils.plotting import METHOD_COLOURS, method_colour, plot_curves, plot_visits, value_constraint_panels


@pytest.fixture
def figures(monkeypatch):
    import matplotlib.pyplot as plt

    figs = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig))
    return figs


def _rows(n, value=1.0, constraint=-1.0):
    """A run whose estimate equals its exact value (the tabular run of Fig. 4 at its optimum)."""
    return [{"iteration": i + 1, "exact_value": value, "exact_constraint_0": constraint, "estimated_value": value,
             "estimated_constraint_0": constraint} for i in range(n)]


def _lines(fig, panel=0):
    return {line.get_label(): line for line in fig.axes[panel].get_lines()}


def test_estimate_over_exact_is_visible_and_colour_marks_the_method(tmp_path, figures):
    runs = {"TABULAR-OffPol-CCE": _rows(5), "ETD-LSTD-OffPol-CCE": _rows(5, 0.5, -2.0)}
    plot_curves(tmp_path / "f.png", value_constraint_panels(runs, 0.0, 2.0))
    lines = _lines(figures[0])
    for name in runs:
        exact, est = lines[f"{name} (exact)"], lines[f"{name} (estimated)"]
        # the same y values, so the estimate must differ in style and lie on top to stay visible
        assert np.array_equal(exact.get_ydata(), est.get_ydata())
        assert exact.get_linestyle() == "-" and est.get_linestyle() == "--"
        assert est.get_marker() not in (None, "None", "") and est.get_zorder() > exact.get_zorder()
        assert mcolors.to_hex(exact.get_color()) == mcolors.to_hex(est.get_color()) == method_colour(name)
    assert method_colour("TABULAR-OffPol-CCE") != method_colour("ETD-LSTD-OffPol-CCE")


def test_etd_has_one_colour_in_fig4_and_fig7(tmp_path, figures):
    plot_curves(tmp_path / "fig4.png", value_constraint_panels(
        {"TABULAR-OffPol-CCE": _rows(3), "ETD-LSTD-OffPol-CCE": _rows(3)}, 0.0, 1.0))
    plot_curves(tmp_path / "fig7.png", value_constraint_panels(
        {"ETD-LSTD-OffPol-CCE": _rows(3), "PTD-LSTD-OffPol-CCE": _rows(3)}, 0.0, 1.0, exact_only=True))
    etd4 = _lines(figures[0])["ETD-LSTD-OffPol-CCE (exact)"].get_color()
    etd7 = _lines(figures[1])["ETD-LSTD-OffPol-CCE (exact)"].get_color()
    assert mcolors.to_hex(etd4) == mcolors.to_hex(etd7) == METHOD_COLOURS["etd-lstd"]


def test_method_names_are_matched_whole():
    assert method_colour("ETD-OffPol-CCE") == METHOD_COLOURS["etd"] != METHOD_COLOURS["etd-lstd"]
    assert method_colour("cce-etd-lstd") == METHOD_COLOURS["etd-lstd"]
    assert method_colour("MDPT_MinConstr") is None  # "ptd" inside a word is no method
    assert method_colour("Off-Pol-CCE") is None


def test_selection_line_is_drawn_at_alpha_minus_margin(tmp_path, figures):
    runs = {"ETD-LSTD-OffPol-CCE": _rows(4)}
    plot_curves(tmp_path / "f.png", value_constraint_panels(runs, 0.0, 1.0, selection={"ETD-LSTD-OffPol-CCE": -1.0}))
    g = _lines(figures[0], panel=1)
    sel = [line for name, line in g.items() if "alpha - margin" in name]
    assert len(sel) == 1 and list(sel[0].get_ydata()) == [-1.0, -1.0]
    assert mcolors.to_hex(sel[0].get_color()) == METHOD_COLOURS["etd-lstd"]
    assert list(g["threshold alpha"].get_ydata()) == [0.0, 0.0]


def test_reachable_states_keep_their_bar_at_zero(tmp_path, figures):
    """Fig. 5: a state reachable from the start that no policy visits keeps its bar (0%), not dropped."""
    a, b = np.zeros(400), np.zeros(400)
    a[[0, 300]] = [0.6, 0.4]
    b[0] = 1.0
    plot_visits(tmp_path / "v.png", {"CCE: V = 1.00": a, "QL: V = 2.00": b}, state_label=lambda s: f"s{s}",
                always=[0, 100, 200, 300])
    ax = figures[0].axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["s0", "s100", "s200", "s300"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["CCE: V = 1.00", "QL: V = 2.00"]
    assert "0%" in [t.get_text() for t in ax.texts]



def test_runs_at_one_selection_level_share_one_visible_line(tmp_path, figures):
    """Fig. 7: ETD and PTD both select at alpha - 1; one line names both instead of one hiding the other."""
    runs = {"ETD-LSTD-OffPol-CCE": _rows(3), "PTD-LSTD-OffPol-CCE": _rows(3)}
    sel = {"ETD-LSTD-OffPol-CCE": -1.0, "PTD-LSTD-OffPol-CCE": -1.0}
    plot_curves(tmp_path / "f.png", value_constraint_panels(runs, 0.0, 1.0, exact_only=True, selection=sel))
    lines = [name for name in _lines(figures[0], panel=1) if "alpha - margin" in name]
    assert lines == ["ETD-LSTD-OffPol-CCE, PTD-LSTD-OffPol-CCE select at alpha - margin = -1"]


def test_a_run_without_a_method_name_keeps_one_colour(tmp_path, figures):
    """`safe-cce train`'s figure names its run "Off-Pol-CCE": its exact and estimated lines share a colour."""
    plot_curves(tmp_path / "f.png", value_constraint_panels({"Off-Pol-CCE": _rows(3)}, 0.0, 1.0))
    lines = _lines(figures[0])
    exact, est = lines["Off-Pol-CCE (exact)"], lines["Off-Pol-CCE (estimated)"]
    assert mcolors.to_hex(exact.get_color()) == mcolors.to_hex(est.get_color())
    assert mcolors.to_hex(exact.get_color()) not in METHOD_COLOURS.values()
