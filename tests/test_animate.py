"""animate: the robot moves in the GIF, still frames, CLI inputs and errors."""

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from smctrack import dump_scenario
from smctrack.cli import main
from smctrack.output.animate import PLATFORM_COLOR, Geometry, _footprint

PLATFORM = np.array([int(PLATFORM_COLOR[i : i + 2], 16) for i in (1, 3, 5)])


def _n_colours(img) -> int:
    """Number of distinct RGB colours of an (h, w, 3) image."""
    a = np.asarray(img).astype(np.int64)
    return int(np.unique((a[..., 0] << 16) | (a[..., 1] << 8) | a[..., 2]).size)


def _robot_centroid(im: Image.Image):
    """Pixel centroid (x, y) and pixel count of the platform's colour in one frame."""
    a = np.asarray(im.convert("RGB")).astype(int)
    mask = np.all(np.abs(a - PLATFORM) <= 20, axis=-1)
    ys, xs = np.nonzero(mask)
    return (xs.mean(), ys.mean(), int(mask.sum())) if xs.size else (None, None, 0)


@pytest.fixture(scope="module")
def saved_run(paper, tmp_path_factory):
    """A 3 s scenario and the signals of its runs, saved by `smctrack simulate --signals`."""
    d = tmp_path_factory.mktemp("anim")
    f = d / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=3.0, name="short")))
    res = CliRunner().invoke(
        main, ["simulate", str(f), "--out", str(d / "run"), "--signals", "--no-figures"]
    )
    assert res.exit_code == 0, res.output
    return f, d / "run" / "signals_tntsm.npz"


def test_footprint_geometry():
    g = Geometry(b=0.75, r=0.15, d=0.3)
    platform, right, left, (mx, my) = _footprint(1.0, 2.0, np.pi / 2, g)
    assert (mx, my) == pytest.approx((1.0, 1.7))  # axle midpoint d behind P_c
    assert np.mean(right, axis=0) == pytest.approx((1.75, 1.7))  # right wheel at +b, heading +y
    assert np.mean(left, axis=0) == pytest.approx((0.25, 1.7))
    span = np.ptp(np.array(right), axis=0)
    assert span[1] == pytest.approx(2 * g.r)  # wheel length = diameter


def test_gif_shows_the_robot_moving(saved_run, tmp_path):
    _, npz = saved_run
    gif = tmp_path / "a.gif"
    res = CliRunner().invoke(
        main, ["animate", str(npz), "--out", str(gif), "--frames", "4", "--dpi", "40", "--fps", "5"]
    )
    assert res.exit_code == 0, res.output
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 4
        frames = []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(im.convert("RGB").copy())
    cents = [_robot_centroid(f) for f in frames]
    assert all(n > 50 for _, _, n in cents), cents  # the platform is drawn in each
    xs = [c[0] for c in cents]
    assert xs[-1] - xs[0] > 5 and np.all(np.diff(xs) > 0), xs  # moving right along the path
    a0, a3 = (np.asarray(f).astype(int) for f in (frames[0], frames[3]))
    assert np.mean(np.any(a0 != a3, axis=-1)) > 0.001


def test_still_frame_is_the_robot_at_that_time(saved_run, tmp_path):
    _, npz = saved_run
    out = {}
    for t in ("0", "3"):
        png = tmp_path / f"s{t}.png"
        res = CliRunner().invoke(
            main, ["animate", str(npz), "--out", str(png), "--still", t, "--dpi", "40"]
        )
        assert res.exit_code == 0, res.output
        with Image.open(png) as im:
            assert im.format == "PNG"
            a = np.asarray(im.convert("RGB"))
            assert _n_colours(a) > 20  # not blank
            out[t] = _robot_centroid(im)
    assert out["0"][2] > 50 and out["3"][2] > 50
    assert out["3"][0] - out["0"][0] > 5


def test_animate_from_a_scenario_with_a_controller(saved_run, tmp_path):
    sc, _ = saved_run
    gif = tmp_path / "b.gif"
    res = CliRunner().invoke(
        main,
        [
            "animate",
            str(sc),
            "--controller",
            "ntsm",
            "--out",
            str(gif),
            "--frames",
            "3",
            "--dpi",
            "30",
        ],
    )
    assert res.exit_code == 0, res.output
    with Image.open(gif) as im:
        assert im.n_frames == 3


def test_animate_a_named_trajectory_of_a_scenario(compare_scenario_file, tmp_path):
    png = {}
    for extra in ([], ["--trajectory", "circle"]):
        out = tmp_path / f"s{len(extra)}.png"
        res = CliRunner().invoke(
            main,
            [
                "animate",
                str(compare_scenario_file),
                "--out",
                str(out),
                "--still",
                "1",
                "--dpi",
                "30",
                *extra,
            ],
        )
        assert res.exit_code == 0, res.output
        png[len(extra)] = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert np.mean(np.any(png[0] != png[2], axis=-1)) > 0.01  # another path is drawn
    res = CliRunner().invoke(
        main,
        [
            "animate",
            str(compare_scenario_file),
            "--out",
            str(tmp_path / "x.gif"),
            "--trajectory",
            "nope",
        ],
    )
    assert res.exit_code == 2 and "trajectory: 'nope' is not in" in res.output


@pytest.mark.parametrize(
    "args,needle",
    [
        (
            ["--controller", "nope", "--out", "x.gif"],
            "controller: no controller 'nope' in the scenario",
        ),
        (["--out", "x.avi"], "out: expected a .gif or .mp4"),
        (["--out", "x.png", "--still", "99"], "still: the time must be in [0, 3] s"),
        (["--out", "x.gif", "--still", "1"], "a still frame is a .png"),
    ],
)
def test_animate_errors_are_one_line_exit_2(saved_run, tmp_path, args, needle):
    sc, _ = saved_run
    args = [a if a not in ("x.gif", "x.avi", "x.png") else str(tmp_path / a) for a in args]
    res = CliRunner().invoke(main, ["animate", str(sc), "--frames", "2", *args])
    assert res.exit_code == 2
    errors = [ln for ln in res.output.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and needle in errors[0], res.output
    assert not list(tmp_path.iterdir())


def test_mp4_without_ffmpeg_names_ffmpeg(saved_run, tmp_path, monkeypatch):
    import smctrack.output.animate as anim

    _, npz = saved_run
    monkeypatch.setattr(anim.shutil, "which", lambda name: None)
    res = CliRunner().invoke(
        main, ["animate", str(npz), "--out", str(tmp_path / "a.mp4"), "--frames", "2"]
    )
    assert res.exit_code == 2
    assert res.output.strip().splitlines()[-1].startswith("error: out: writing .mp4 needs ffmpeg")
    assert not (tmp_path / "a.mp4").exists()


@pytest.mark.skipif(__import__("shutil").which("ffmpeg") is None, reason="ffmpeg not installed")
def test_mp4_with_ffmpeg(saved_run, tmp_path):
    _, npz = saved_run
    mp4 = tmp_path / "a.mp4"
    res = CliRunner().invoke(
        main, ["animate", str(npz), "--out", str(mp4), "--frames", "3", "--dpi", "30"]
    )
    assert res.exit_code == 0, res.output
    data = mp4.read_bytes()
    assert data[4:8] == b"ftyp" and len(data) > 1000


def test_missing_or_bad_npz(tmp_path):
    res = CliRunner().invoke(
        main, ["animate", str(tmp_path / "no.npz"), "--out", str(tmp_path / "a.gif")]
    )
    assert res.exit_code == 2 and "no such file" in res.output
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    res = CliRunner().invoke(main, ["animate", str(bad), "--out", str(tmp_path / "a.gif")])
    assert res.exit_code == 2 and "not a saved smctrack result" in res.output


def test_side_panels_draw_the_plots_envelope(saved_run):
    """The torque and error panels draw smctrack.output.plots.envelope (one envelope helper): every
    point drawn is a sample of the run, each bin's extremes are among them."""
    from smctrack import Result
    from smctrack.output.animate import ENVELOPE_POINTS, _Scene, geometry_of
    from smctrack.output.plots import envelope

    r = Result.load(saved_run[1])
    assert r.n > ENVELOPE_POINTS  # the envelope thins these signals
    scene = _Scene(r, geometry_of(r), dpi=50)
    try:
        at, ae = scene.fig.axes[1], scene.fig.axes[2]
        for line, (t, y) in zip(
            at.get_lines()[:2] + ae.get_lines()[:1],
            [(r.t[:-1], r.torque[:-1, 0]), (r.t[:-1], r.torque[:-1, 1]), (r.t, r.position_error)],
            strict=True,
        ):
            te, ye = envelope(t, y, ENVELOPE_POINTS)
            np.testing.assert_array_equal(line.get_xdata(), te)
            np.testing.assert_array_equal(line.get_ydata(), ye)
            assert ye.max() == y.max() and ye.min() == y.min() and np.all(np.isin(te, t))
    finally:
        scene.close()


def test_a_path_too_far_to_draw_is_one_line(tmp_path):
    """Finite samples near 1e308 overflowed matplotlib's axis limits ('Axis limits cannot be
    NaN or Inf', with a RuntimeWarning)."""
    from smctrack.engine.result import SIGNAL_COLUMNS, Result

    t = np.linspace(0.0, 1.0, 5)
    data = np.zeros((5, len(SIGNAL_COLUMNS)))
    data[:, 0] = 1e308
    npz = Result(t=t, data=data, ref=np.zeros((5, 9)), controller="ntsm", label="far").save(
        tmp_path / "far.npz"
    )
    out = tmp_path / "f.png"
    res = CliRunner().invoke(main, ["animate", str(npz), "--out", str(out), "--still", "0"])
    assert res.exit_code == 2
    assert res.output.splitlines() == [
        "error: far: the path reaches |x| or |y| = 1e+308 m, too far to draw (at most 1e+100 m)"
    ]
    assert not out.exists()


def test_a_label_with_dollar_signs_is_drawn_as_written(saved_run, tmp_path):
    """A saved result's label is free text: '$' would be parsed as matplotlib's mathematics
    (a 4-line ParseSyntaxException for '$\\frac{$'); it is drawn as it is written."""
    import dataclasses

    from smctrack import Result

    r = dataclasses.replace(Result.load(saved_run[1]), label="$\\frac{$")
    src = r.save(tmp_path / "dollar.npz")
    res = CliRunner().invoke(
        main, ["animate", str(src), "--still", "1", "--out", str(tmp_path / "d.png")]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig = r.plot()
    fig.canvas.draw()  # (the title and legend are laid out: parsed)
