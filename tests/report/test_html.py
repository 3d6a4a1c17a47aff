"""The self-contained HTML report and the verdicts against the paper."""

from __future__ import annotations

import base64
import os
import re
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pytest
from matplotlib.figure import Figure

from coadapt.errors import CoadaptError
from coadapt.pages import html, run_report
from coadapt.report import claims, tables

LABELS = ["blue", "red", "orange", "green"]
OPTIMAL = {
    "before": dict.fromkeys(LABELS, 6.0),
    # CA- runs recover to about 9.5 per agent (conftest): at this optimum, within 0.5.
    "after": {"blue": 9.5, "red": 9.0, "orange": 9.5, "green": 10.0},
}


@pytest.fixture(scope="module")
def table(metrics: pd.DataFrame) -> pd.DataFrame:
    return tables.table_one(metrics, 1000, optimal=OPTIMAL)


def _small_figure() -> Figure:
    fig = Figure(figsize=(2, 1.5))
    fig.subplots().plot([0, 1], [1, 0])
    return fig


def _report_sections(table: pd.DataFrame, detections: pd.DataFrame) -> list[html.Section]:
    return run_report.reproduction_sections(
        table=table,
        figures={"Learning curves": _small_figure()},
        verdicts=claims.verdicts_vs_paper(table),
        detections=detections,
        config_toml='[experiment]\nname = "<paper & co>"\nseeds = 10\n',
        run_time_s=3723.4,
        machine={"device": "cpu"},
        discussion=["CA-VDN recovers.\n\nVDN does not."],
    )


def test_report_is_self_contained(
    table: pd.DataFrame, detections: pd.DataFrame, tmp_path: Path
) -> None:
    path = html.build_report(
        tmp_path / "report.html",
        title="Reproduction <1>",
        sections=_report_sections(table, detections),
    )
    text = path.read_text()
    assert text.startswith("<!DOCTYPE html>")
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(uris) == 1
    assert base64.b64decode(uris[0]).startswith(b"\x89PNG\r\n\x1a\n")
    # No external resources: no links, scripts or remote sources.
    assert not re.search(r"<(link|script)\b", text)
    assert not re.search(r'(src|href)="(?!data:|#)', text)
    assert "<style>" in text
    assert "Reproduction &lt;1&gt;" in text


def test_report_shows_the_table_config_and_facts(
    table: pd.DataFrame, detections: pd.DataFrame, tmp_path: Path
) -> None:
    text = html.build_report(
        tmp_path / "report.html", title="R", sections=_report_sections(table, detections)
    ).read_text()
    assert (tmp_path / "report.html").is_file()
    row = table.set_index(["algorithm", "agent", "phase"]).loc[("ca-vdn", "team", "after")]
    half = (row["ci95_high"] - row["ci95_low"]) / 2
    assert f"<td>{row['mean']:.2f} ± {half:.2f}</td>" in text
    assert "<td>-74.20 ± 18.14</td>" in text  # the published table alongside
    assert "name = &quot;&lt;paper &amp; co&gt;&quot;" in text
    assert "1 h 02 min 03 s" in text and "<dd>cpu</dd>" in text
    assert "<p>CA-VDN recovers.</p><p>VDN does not.</p>" in text
    assert "Detection delays" in text and "<td>45.0</td>" in text  # VDN's mean delay
    assert text.count("class='verdict yes'") == 4
    titles = re.findall(r'<a href="#([a-z0-9-]+)">', text)
    assert all(f'<section id="{slug}">' in text for slug in titles)
    assert titles[0] == "does-it-match-the-paper"


def test_report_is_deterministic_and_atomic(
    table: pd.DataFrame, detections: pd.DataFrame, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    sections = _report_sections(table, detections)
    text = html.render_report("R", sections)
    # Built again from scratch (a new figure, new verdicts), the page is byte for byte the same.
    assert html.render_report("R", _report_sections(table.copy(), detections.copy())) == text
    path = html.build_report(tmp_path / "report.html", title="R", sections=sections)
    assert path.read_text() == text
    old = path.read_bytes()

    def fail(src: str, dst: str) -> None:
        raise OSError("no space left")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="no space"):
        html.build_report(path, title="Changed", sections=sections)
    assert path.read_bytes() == old
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]


def test_blocks(tmp_path: Path) -> None:
    png = tmp_path / "plot.png"
    png.write_bytes(_png_bytes())
    sections = [
        html.Section(
            "Sweep",
            [
                html.Table(
                    pd.DataFrame({"x": [1.23456, float("nan")], "name": ["a<b", "c"]}), caption="T"
                ),
                html.Image(png, caption="from a file"),
                html.Section("Nested", [html.KeyValues({"k": 2.5})]),
            ],
        ),
        html.Section("Nested"),
    ]
    text = html.render_report("R", sections)
    assert "<td>1.23</td><td>a&lt;b</td>" in text and "<td>–</td>" in text
    assert '<section id="nested">' in text and '<section id="nested-2">' in text
    assert '<a href="#nested">' in text  # the top-level one keeps the plain anchor
    with pytest.raises(CoadaptError, match="not a PNG"):
        html.render_report("R", [html.Section("S", [html.Image(b"GIF89a")])])
    with pytest.raises(CoadaptError, match="does not exist"):
        html.render_report("R", [html.Section("S", [html.Image(tmp_path / "missing.png")])])
    with pytest.raises(CoadaptError, match="at least one section"):
        html.build_report(tmp_path / "r.html", title="R", sections=[])


def _png_bytes() -> bytes:
    from coadapt.report.figures import figure_bytes

    return figure_bytes(_small_figure(), "png", dpi=30)


def test_verdicts_hold_on_paper_like_results(table: pd.DataFrame) -> None:
    verdicts = claims.verdicts_vs_paper(table)
    assert [v.verdict for v in verdicts] == ["yes", "yes", "yes", "yes"]
    measured = table.set_index(["algorithm", "agent", "phase"])
    assert (
        verdicts[2].numbers["ca-vdn.team_after"]
        == measured.loc[("ca-vdn", "team", "after"), "mean"]
    )
    assert verdicts[2].numbers["ca-vdn.reference"] == 38.0
    assert "-240.00" in verdicts[2].evidence  # the paper's VDN team after the malfunction
    gaps = [abs(measured.loc[("vdn", label, "before"), "mean"] - 6.0) for label in LABELS]
    assert verdicts[0].numbers["vdn.max_gap"] == pytest.approx(max(gaps))
    assert verdicts[3].numbers["agents_separated"] == 4.0


def test_verdicts_fail_when_the_method_does_not_recover(
    make_metrics: Callable[..., pd.DataFrame],
) -> None:
    # "plain" learns like VDN (no recovery); call it CA-VDN.
    metrics = make_metrics(algorithms=("vdn", "plain"), seeds=(0, 1, 2, 3))
    metrics["algorithm"] = metrics["algorithm"].replace({"plain": "ca-vdn"})
    verdicts = claims.verdicts_vs_paper(tables.table_one(metrics, 1000), optimal=OPTIMAL)
    assert verdicts[0].verdict == "yes"
    assert verdicts[2].verdict == "no" and "not recovered" in verdicts[2].evidence
    assert verdicts[3].verdict == "no"


def test_verdict_options_and_missing_data(table: pd.DataFrame, metrics: pd.DataFrame) -> None:
    assert claims.verdicts_vs_paper(table, margin=0.01)[0].verdict == "no"
    plain = tables.table_one(metrics, 1000)  # no optimum: recovery judged against the before level
    verdicts = claims.verdicts_vs_paper(plain)
    assert verdicts[0].verdict == "cannot tell"
    assert verdicts[2].verdict == "yes" and "before the malfunction" in verdicts[2].evidence
    only_vdn = plain[plain["algorithm"] == "vdn"]
    assert {v.verdict for v in claims.verdicts_vs_paper(only_vdn)} == {"cannot tell"}
    with pytest.raises(CoadaptError, match="recovery_fraction"):
        claims.verdicts_vs_paper(table, recovery_fraction=0.0)


def test_a_folder_where_the_report_goes_is_refused_and_left_alone(tmp_path: Path) -> None:
    """Never ``<folder>/report.html``: a folder at the path is the user's, and one line says so."""
    folder = tmp_path / "report.html"
    folder.mkdir()
    (folder / "mine.txt").write_text("mine")
    with pytest.raises(CoadaptError, match=r"report.html' is a folder, not a report file; remove"):
        html.build_report(folder, title="R", sections=[html.Section("S")])
    assert [p.name for p in folder.iterdir()] == ["mine.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]


def test_the_page_is_its_shipped_template_with_the_style_sheet_inlined(tmp_path: Path) -> None:
    """The template and its CSS ship with the package (package data), and the page holds the
    style sheet itself, not a link to it."""
    import importlib.resources
    import tomllib

    templates = importlib.resources.files("coadapt.pages") / "templates"
    css = (templates / "report.css").read_text()
    assert (templates / "report.html.j2").is_file() and "border-collapse" in css
    root = Path(__file__).resolve().parents[2]
    package_data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "pages/templates/*" in package_data["package-data"]["coadapt"]
    text = html.render_report("T", [html.Section("S", [html.Paragraph("p")])])
    assert f"<style>\n{css}</style>" in text and "<link" not in text
    assert text.startswith("<!DOCTYPE html>\n<html lang='en'>") and text.endswith("</html>\n")
