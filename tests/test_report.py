"""report.html of reproduce and compare: self-contained, and rendered by headless Chromium."""

import base64
import re
import shutil
import subprocess

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None,
    reason="headless Chromium is not installed (apt-get install chromium); .ci/run installs it",
)

# verdict and status cell backgrounds of report.py's CSS
HOLDS, FAILS, UNSURE = (212, 237, 218), (248, 215, 218), (255, 243, 205)
TNTSM_RED = (214, 39, 40)  # T-NTSM's line colour in the figures


def _n_colours(img) -> int:
    """Number of distinct RGB colours of an (h, w, 3) image."""
    a = np.asarray(img).astype(np.int64)
    return int(np.unique((a[..., 0] << 16) | (a[..., 1] << 8) | a[..., 2]).size)


def _run(fixture_value):
    res, out = fixture_value
    assert res.exit_code in (0, 3), res.output  # (3: compare_run's "wild" diverges)
    return out


@pytest.mark.parametrize("which,n_figures", [("reproduce_run", 7), ("compare_run", 11)])
def test_report_html_is_self_contained(which, n_figures, request):
    out = _run(request.getfixturevalue(which))
    text = (out / "report.html").read_text()
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert not re.search(r"""(src|href)\s*=\s*["'](https?:|//|file:)""", text)
    assert "<script" not in text and "<link" not in text
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(uris) == n_figures
    assert all(base64.b64decode(u)[:8] == b"\x89PNG\r\n\x1a\n" for u in uris)


def test_study_report_colours_every_verdict(reproduce_run):
    out = _run(reproduce_run)
    text = (out / "report.html").read_text()
    import json

    claims = json.loads((out / "claims.json").read_text())["claims"]
    cls = {"holds": "holds", "does not hold": "fails", "inconclusive": "unsure"}
    for c in claims:
        assert f'<td class="{cls[c["verdict"]]}">{c["verdict"]}</td>' in text


def _screenshot(html, png, tmp_path):
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        f"--screenshot={png}",
        "--window-size=1200,2000",
        html.resolve().as_uri(),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    assert png.is_file(), proc.stderr[-2000:]
    from PIL import Image

    with Image.open(png) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def _count(img, rgb, tol=4) -> int:
    return int(np.sum(np.all(np.abs(img - np.array(rgb)) <= tol, axis=-1)))


@needs_chromium
@pytest.mark.parametrize("which", ["reproduce_run", "compare_run"])
def test_report_renders_in_headless_chromium(which, request, tmp_path):
    out = _run(request.getfixturevalue(which))
    img = _screenshot(out / "report.html", tmp_path / "shot.png", tmp_path)
    assert img.shape == (2000, 1200, 3)
    assert _n_colours(img) > 50  # not one colour
    ink = np.mean(np.any(img < 235, axis=-1))
    assert 0.03 < ink < 0.8, ink  # text and tables, not blank
    if which == "reproduce_run":  # the coloured verdict cells are on the first screen
        assert sum(_count(img, c) for c in (HOLDS, FAILS, UNSURE)) > 2000
    else:  # the diverged run's status cell and the first embedded path figure
        assert _count(img, FAILS) > 500
        assert _count(img, TNTSM_RED, tol=30) > 100


@needs_chromium
@pytest.mark.parametrize("which", ["reproduce_run", "compare_run"])
def test_narrow_report_does_not_widen_the_page(which, request, tmp_path):
    """At 400 px wide tables scroll in their own box and figures shrink: the page is no wider
    than the window (measured by a script added to a copy of the report)."""
    out = _run(request.getfixturevalue(which))
    text = (out / "report.html").read_text()
    assert '<meta name="viewport"' in text and 'class="scroll"' in text
    probe = tmp_path / "probe.html"
    probe.write_text(
        text.replace(
            "</body>",
            "<script>document.body.setAttribute('data-w', "
            "document.documentElement.scrollWidth + ',' + "
            "window.innerWidth)</script></body>",
        )
    )
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--window-size=400,2000",
        "--dump-dom",
        probe.resolve().as_uri(),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    width = re.search(r'data-w="(\d+),(\d+)"', proc.stdout)
    assert width, proc.stderr[-2000:]
    page, window = int(width.group(1)), int(width.group(2))
    assert window < 600 and page <= window  # (Chromium's narrowest window is about 500 px)


def _table_i_metrics(nftsm_isv_l: float) -> dict:
    row = {"iae_u": 1.233, "iae_w": 1.233, "isv_l": 5.658e6, "isv_r": 6.292e4}
    return {
        "tntsm": {**row, "iae_u": 1.261},
        "ntsm": dict(row),
        "nftsm": {**row, "isv_l": nftsm_isv_l},
    }


@pytest.mark.parametrize(("nftsm_isv_l", "agree"), [(5.6581e6, True), (5.8e6, False)])
def test_table_i_says_why_its_isv_is_not_the_papers_and_why_ntsm_and_nftsm_agree(
    nftsm_isv_l, agree
):
    """table.md: the ISV column beside the paper's values of about 1 gets its note; the
    NTSM / NFTSM note only where the two agree to 4 digits."""
    from smctrack.output.report import table_i_markdown
    from smctrack.studies.reproduce import table_i

    metrics = _table_i_metrics(nftsm_isv_l)
    text = table_i_markdown(metrics, table_i(metrics))
    assert "Note: ISV: the paper's values (1.04-1.81)" in text
    assert "evidently another normalisation" in text and "docs/results.md" in text
    assert ("Note: NTSM and NFTSM agree to within 2e-05" in text) == agree
    if agree:
        assert "mu sig^gamma(eps1)" in text and "sign(s) is the same at every sample" in text


def test_report_html_notes_table_i_like_table_md(reproduce_run):
    out = _run(reproduce_run)
    page = (out / "report.html").read_text()
    table = page.split("<h2>Table I", 1)[1].split("<h2>", 1)[0]
    assert "evidently another normalisation" in table
    assert "evidently another normalisation" in (out / "table.md").read_text()
