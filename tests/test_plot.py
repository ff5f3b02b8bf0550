"""`physcap plot` and app.plot: what each panel draws (against the motion's own arrays and
analytic derivatives), the notes for absent keys, bad input, and the plot.png that
`simulate` and `replay` write (their simulation replaced by a stand-in: no compilation)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from physcap_jax.app.plot import check_plot_motion, com_velocity, dof_groups, motion_figure
from physcap_jax.body.models import BODY_MODELS
from physcap_jax.cli.main import main

REPO = Path(__file__).resolve().parents[1]


def walk_like(T: int = 40, fps: float = 20.0, body: str = "vondrak18") -> dict:
    """A motion.npz dict built from closed forms: q of sines, a centre of mass moving at
    1.2 m/s with a 2 Hz bob, alternating foot contacts, a vertical force."""
    model = BODY_MODELS[body]
    t = np.arange(T) / fps
    q = np.zeros((T, model.ndof))
    q[:, 6:] = 0.3 * np.sin(2 * np.pi * 1.0 * t[:, None] + np.arange(model.nang))
    com = np.stack([1.2 * t, 0.02 * np.sin(2 * np.pi * t), 0.95 + 0.03 * np.cos(4 * np.pi * t)],
                   1)
    contact = np.zeros((T, model.nbody), bool)
    names = model.part_names
    r = names.index("r_foot" if "r_foot" in names else "r_shin")
    lf = names.index("l_foot" if "l_foot" in names else "l_shin")
    contact[:, r] = (np.arange(T) % 10) < 6
    contact[:, lf] = (np.arange(T) % 10) >= 4
    grf = np.stack([np.zeros(T), np.zeros(T), 735.0 + 50 * np.sin(4 * np.pi * t)], 1)
    pos = np.zeros((T, model.nbody, 3))
    quat = np.tile([1.0, 0, 0, 0], (T, model.nbody, 1))
    return {"fps": fps, "body_model": body, "joints": np.zeros((T, 15, 3)), "q": q,
            "body_pos": pos, "body_quat": quat, "contact": contact, "com": com, "grf": grf,
            "mass": 75.0}


def _lines(ax) -> dict:
    return {ln.get_label(): ln for ln in ax.get_lines()}


def test_panels_draw_the_motion():
    m = walk_like()
    fig, notes = motion_figure(m, "runs/walk/motion.npz")
    assert notes == []
    axes = fig.get_axes()
    assert len(axes) == 7
    t = np.arange(40) / 20.0
    names = BODY_MODELS["vondrak18"].dof_names()
    legs, arms, trunk = (_lines(a) for a in axes[:3])
    # every angular DOF once, in degrees, in its panel; left side dashed
    assert len(legs) + len(arms) + len(trunk) == len(names) - 4  # no root x, y, z, heading
    for panel in (legs, arms, trunk):
        for label, ln in panel.items():
            i = names.index(label)
            np.testing.assert_allclose(ln.get_xdata(), t)
            np.testing.assert_allclose(ln.get_ydata(), np.degrees(m["q"][:, i]))
            assert (ln.get_linestyle() == "--") == label.startswith("l_")
    assert {"r_knee_y", "l_ankle_y", "r_hip_x"} <= set(legs)
    assert {"r_elbow_y", "l_shoulder_z"} <= set(arms)
    assert {"root_ry", "root_rx", "spine_y", "neck_z"} <= set(trunk)
    assert legs["r_knee_y"].get_color() == legs["l_knee_y"].get_color()
    # centre of mass: height, and the velocity against the analytic derivative
    np.testing.assert_allclose(_lines(axes[3])["height"].get_ydata(), m["com"][:, 2])
    v = _lines(axes[4])
    vz = -0.03 * 4 * np.pi * np.sin(4 * np.pi * t)
    vy = 0.02 * 2 * np.pi * np.cos(2 * np.pi * t)
    inner = slice(1, -1)  # central differences: O(h^2) there, one-sided at the ends
    np.testing.assert_allclose(v["vertical velocity"].get_ydata()[inner], vz[inner], atol=0.03)
    np.testing.assert_allclose(v["horizontal speed"].get_ydata()[inner],
                               np.hypot(1.2, vy)[inner], atol=0.01)
    # contacts: one row per part in contact, feet first, spans where the flag is set
    ax = axes[5]
    assert [x.get_text() for x in ax.get_yticklabels()] == ["r_foot", "l_foot"]
    bars = ax.collections
    assert len(bars) == 2
    for coll, b in zip(bars, (BODY_MODELS["vondrak18"].part_index("r_foot"),
                              BODY_MODELS["vondrak18"].part_index("l_foot"))):
        covered = np.zeros(40, bool)
        for path in coll.get_paths():
            x0, x1 = path.vertices[:, 0].min(), path.vertices[:, 0].max()
            covered |= (t > x0) & (t < x1)
        np.testing.assert_array_equal(covered, m["contact"][:, b])
    # ground reaction force and the body weight
    f = _lines(axes[6])
    np.testing.assert_allclose(f["z"].get_ydata(), m["grf"][:, 2])
    np.testing.assert_allclose(f["body weight (75 kg)"].get_ydata(), [75 * 9.81] * 2)


def test_absent_keys_leave_notes():
    m = walk_like(body="vondrak13")
    del m["grf"], m["mass"]
    m["contact"][:] = False
    fig, notes = motion_figure(m, "retarget.npz")
    assert notes == ["no part is in contact in any frame",
                     "no grf key: ground reaction force not plotted"]
    texts = [t.get_text() for t in fig.get_axes()[6].texts]
    assert texts == ["no grf key: ground reaction force not plotted"]
    # another tool's npz: only fps and com
    fig, notes = motion_figure({"fps": 30.0, "com": np.zeros((5, 3))}, "other.npz")
    assert notes == ["no q key: joint angles not plotted", "no contact key: contacts not "
                     "plotted", "no grf key: ground reaction force not plotted"]
    assert len(fig.get_axes()[3].get_lines()) == 1


def test_dof_groups_cover_both_models():
    for model in BODY_MODELS.values():
        names = model.dof_names()
        g = dof_groups(names)
        flat = sorted(g["legs"] + g["arms"] + g["trunk"])
        assert flat == [i for i, n in enumerate(names)
                        if n not in ("root_x", "root_y", "root_z", "root_rz")]
        assert all(names[i][:2] in ("r_", "l_") for i in g["legs"] + g["arms"])


def test_com_velocity_is_the_central_difference():
    com = np.cumsum(np.random.default_rng(0).normal(size=(6, 3)), 0)
    v = com_velocity(com, 10.0)
    np.testing.assert_allclose(v[2], (com[3] - com[1]) * 10.0 / 2)
    np.testing.assert_allclose(v[0], (com[1] - com[0]) * 10.0)
    assert com_velocity(com[:1], 10.0).tolist() == [[0.0, 0.0, 0.0]]


def test_cli_plot_writes_a_png(tmp_path, capsys):
    import cv2

    p = tmp_path / "run" / "motion.npz"
    p.parent.mkdir()
    m = walk_like()
    del m["grf"]
    np.savez(p, **m)
    assert main(["plot", str(p)]) == 0
    out = capsys.readouterr().out
    png = p.with_suffix(".png")
    assert f"-> {png}" in out and "left out: no grf key" in out and "40 frames" in out
    img = cv2.imread(str(png))
    assert img.shape == (1300, 1000, 3)
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # not blank
    svg = tmp_path / "f" / "fig.svg"
    assert main(["plot", str(p), "--out", str(svg)]) == 0
    assert svg.read_text().lstrip().startswith("<?xml")
    assert sorted(os.listdir(p.parent)) == ["motion.npz", "motion.png"]  # no temp files


@pytest.mark.parametrize("make, field", [
    (lambda d: None, "motion file not found"),
    (lambda d: (d / "m.npz").write_bytes(b"PK\x03\x04garbage" * 10), "not a valid .npz"),
    (lambda d: np.savez(d / "m.npz", com=np.zeros((4, 3))), "fps: missing"),
    (lambda d: np.savez(d / "m.npz", fps=-1.0, com=np.zeros((4, 3))), "fps: must be"),
    (lambda d: np.savez(d / "m.npz", fps=30.0, com=np.zeros((4, 2))), "com: expected shape"),
    (lambda d: np.savez(d / "m.npz", fps=30.0, com=np.zeros((4, 3)), grf=np.zeros((5, 3))),
     "grf: expected shape (T=4, 3)"),
    (lambda d: np.savez(d / "m.npz", fps=30.0, com=np.full((4, 3), np.nan)), "com: contains"),
    (lambda d: np.savez(d / "m.npz", fps=30.0, contact=np.full((4, 2), 0.5)), "contact: must"),
    (lambda d: np.savez(d / "m.npz", fps=30.0, joints=np.zeros((4, 15, 3))), "nothing to plot"),
])
def test_cli_plot_bad_motion_exit_2_nothing_written(tmp_path, capsys, make, field):
    make(tmp_path)
    out = tmp_path / "o" / "p.png"
    assert main(["plot", str(tmp_path / "m.npz"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"physcap plot: error: {tmp_path / 'm.npz'}: ") and field in err
    assert err.count("\n") == 1 and "plot: error: plot:" not in err
    assert not out.parent.exists()


def test_cli_plot_bad_out(tmp_path, capsys):
    p = tmp_path / "m.npz"
    np.savez(p, **walk_like(T=4))
    for out, why in ((tmp_path / "x.jpg", "must end in .png, .pdf, .svg"),
                     (tmp_path, "is a directory"), (p, "must end in")):
        assert main(["plot", str(p), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert why in err and err.count("\n") == 1, err
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]


# --------------------------------------------------------------- simulate / replay glue


def _stand_in(calls):
    """A simulate_scene/replay replacement that writes a closed-form motion."""
    from physcap_jax.io.motion import save_motion

    def run(*args, **kw):
        out = Path(args[1])
        calls.append(kw)
        m = walk_like(T=10, body="vondrak13")
        del m["mass"]
        save_motion(out / "motion.npz", **m)
        return {"out_dir": str(out), "motion": str(out / "motion.npz"), "preview": None,
                "body_model": "vondrak13", "frames": 10, "fps": 20.0, "steps": 10,
                "duration_s": 0.5, "sim_s": 0.1, "compile_s": 0.0, "steps_per_s": 100.0,
                "max_penetration_m": 0.0, "final_com": [0.0, 0.0, 1.0], "incomplete": None,
                "pushes": []}

    return run


def test_simulate_and_replay_write_plot_png(tmp_path, monkeypatch, capsys):
    import physcap_jax.app.replay as app_replay
    import physcap_jax.app.simulate as app_simulate

    calls = []
    monkeypatch.setattr(app_simulate, "simulate_scene", _stand_in(calls))
    monkeypatch.setattr(app_replay, "replay", _stand_in(calls))
    scene = tmp_path / "s.yaml"
    scene.write_text("body: vondrak13\nduration: 0.1\n")
    out = tmp_path / "sim"
    assert main(["simulate", str(scene), "--out", str(out), "--no-progress"]) == 0
    assert "motion.npz, plot.png}" in capsys.readouterr().out
    assert (out / "plot.png").stat().st_size > 10000 and calls[-1]["camera"] == "follow"
    out2 = tmp_path / "sim2"
    assert main(["simulate", str(scene), "--out", str(out2), "--no-progress", "--no-plot",
                 "--camera", "fixed"]) == 0
    assert not (out2 / "plot.png").exists() and calls[-1]["camera"] == "fixed"
    ctl = REPO / "configs" / "controllers" / "stand.json"
    out3 = tmp_path / "rep"
    assert main(["replay", str(ctl), "--out", str(out3), "--no-progress", "--camera",
                 "fixed"]) == 0
    assert "plot.png}" in capsys.readouterr().out
    assert (out3 / "plot.png").is_file() and calls[-1]["camera"] == "fixed"
    # a directory where plot.png goes is refused before any work
    (tmp_path / "busy" / "plot.png").mkdir(parents=True)
    n = len(calls)
    assert main(["simulate", str(scene), "--out", str(tmp_path / "busy")]) == 2
    assert "plot.png is a directory" in capsys.readouterr().err and len(calls) == n


def test_check_plot_motion_accepts_a_validated_motion():
    from physcap_jax.io.motion import validate_motion

    m = validate_motion(walk_like(T=5))
    got = check_plot_motion(m, "m.npz")
    assert got["T"] == 5 and got["body_model"] == "vondrak18" and got["mass"] == 75.0
    assert got["contact"].dtype == bool


def test_a_long_motion_draws_every_kth_frame(monkeypatch):
    import physcap_jax.app.plot as plot

    monkeypatch.setattr(plot, "MAX_CURVE_POINTS", 15)
    m = walk_like(T=40)
    fig, notes = plot.motion_figure(m, "long.npz")
    assert notes == ["curves drawn from 1 frame in 3 (of 40)"]
    t = np.arange(40) / 20.0
    h = _lines(fig.get_axes()[3])["height"]
    np.testing.assert_allclose(h.get_xdata(), t[::3])
    np.testing.assert_allclose(h.get_ydata(), m["com"][::3, 2])
    # the contact spans still come from every frame
    spans = fig.get_axes()[5].collections[0].get_paths()
    assert len(spans) == 4  # frames 0-5, 10-15, 20-25, 30-35
