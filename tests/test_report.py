"""`dinloc report` on `tiny`: every image, script and link of the page resolves to a file in DIR."""

from __future__ import annotations

from html.parser import HTMLParser
from pathlib import Path

from dinloc_jax.cli import main as cli


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs: list[str] = []
        self.sections: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for key in ("src", "href"):
            if a.get(key):
                self.refs.append(a[key])
        if tag == "section":
            self.sections.append(a.get("id", ""))


def test_report_references_resolve(tiny_map, tiny_dataset, tmp_path, capsys):
    from dinloc_jax import LocalizeConfig, localize

    results = tmp_path / "d-inloc.txt"
    localize(tiny_map, tiny_dataset, "query_dynamic", results, LocalizeConfig(variant="d-inloc"), progress=False,
             limit=4)
    out = tmp_path / "report"
    assert cli(["report", str(results), "--map", str(tiny_map), "--dataset", str(tiny_dataset),
                "--split", "query_dynamic", "--out", str(out)]) == 0
    page = (out / "index.html").read_text()
    parser = _Refs()
    parser.feed(page)
    local = [r for r in parser.refs if not r.startswith("#")]
    assert not [r for r in local if "://" in r or r.startswith("/")], "the page must not reference outside DIR"
    missing = [r for r in local if not (out / r).is_file()]
    assert not missing, missing
    assert any(r.endswith("plotly.min.js") for r in local) and any(r.endswith("curves.png") for r in local)
    # every query of the split has a section and its anchors point at one
    from dinloc_jax.data.dataset import load

    names = load(tiny_dataset, splits=("query_dynamic",), check_files=False)["query_dynamic"].names
    assert sorted(parser.sections) == sorted(f"q-{n}" for n in names)
    anchors = {r[1:] for r in parser.refs if r.startswith("#")}
    assert anchors <= set(parser.sections)
    # queries without a pose (only the first 4 were localized) show as not localized, without an estimate image
    localized = len(results.read_text().splitlines())
    assert 0 < localized <= 4
    assert page.count("not localized") == len(names) - localized
    assert len(list((out / "img").glob("*_estimate.jpg"))) == localized
    assert Path(out / "plotly.min.js").stat().st_size > 1_000_000


def test_report_bad_results_file_is_named(tiny_map, tiny_dataset, tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("q1 1 0 0\n")
    code = cli(["report", str(bad), "--map", str(tiny_map), "--dataset", str(tiny_dataset),
                "--split", "query_dynamic", "--out", str(tmp_path / "r")])
    assert code == 2
    assert "bad.txt" in capsys.readouterr().err
