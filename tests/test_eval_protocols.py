"""Protocol configs and published numbers, checked against the paper's .tex source."""

import re

import pytest

from eval.protocols import list_protocols, load_protocol, protocol_for, published_table, published_tables
from wildpose.errors import InputError

BASELINES = ["MASt3R-SLAM", "VGGT", "pi3", "DROID-SLAM", "WildGS-SLAM", "MegaSaM", "ViPE", "WildPose"]


def _tex_rows(tex: str, label: str) -> list[list[float | None]]:
    """Numeric cells of every body row of the tabular that the \\label belongs to."""
    pos = tex.index(f"\\label{{{label}}}")
    start = tex.rindex("\\begin{tabular}", 0, pos)
    body = tex[tex.index("\\midrule", start): tex.index("\\bottomrule", start)]
    rows = []
    for raw in body.split("\\\\"):
        raw = re.sub(r"\\cite\{[^}]*\}|\\rlap\{\$\^\{\\\w+\}\$\}|\\cellcolor(\[[^]]*\])?\{[^}]*\}", "", raw)
        raw = raw.replace("\\midrule", "").replace("\\textit{OOM}", "-")
        switches = "\\yess" in raw or "\\noo" in raw  # ablation rows: every cell is a value (switch off/on = 0/1)
        raw = raw.replace("\\noo", "0").replace("\\yess", "1")
        cells = [c.strip() for c in raw.split("&")]
        if len(cells) < 2 or "multicolumn" in raw:
            continue
        values = []
        for c in cells if switches else cells[1:]:
            c = re.sub(r"\\(fs|nd|rd|textbf|bf)(?![A-Za-z])", "", c).replace("{", "").replace("}", "").strip()
            values.append(None if c in ("-", "") else float(c))
        rows.append(values)
    return rows


@pytest.fixture(scope="module")
def tex(shared_data):
    path = shared_data.parent / "paper" / "wildpose-cvpr2026.tex"
    if not path.is_file():
        pytest.skip(f"paper source not found at {path}")
    return path.read_text()


def test_every_published_value_matches_the_paper(tex):
    tables = published_tables()
    assert set(tables) >= {"wildslam_mocap", "bonn", "tum_dynamic", "tum_static", "7scenes", "pose_others",
                           "scannet", "runtime", "bonn_depth"}
    for key, table in tables.items():
        parsed = _tex_rows(tex, table.label)
        assert len(parsed) == len(table.rows), key
        for row, values in zip(table.rows, parsed):
            assert list(row.values) == values, f"{key} / {row.method}"


def test_spot_values_and_baseline_rows():
    assert published_table("bonn").row("WildGS-SLAM").value(published_table("bonn"), "Avg.") == 2.31
    assert published_table("wildslam_mocap").row("VGGT").values[1] == 87.2
    assert published_table("scannet").row("MegaSaM").values[0] is None
    assert published_table("bonn_depth").row("WildPose").values == (0.12, 0.22, 96.3)
    for key in ("wildslam_mocap", "bonn", "tum_dynamic", "tum_static", "7scenes", "pose_others"):
        assert [r.method for r in published_table(key).rows] == BASELINES, key


def test_protocols_line_up_with_their_tables():
    for name in list_protocols():
        p = load_protocol(name)
        assert len(p.sequences) == len(p.columns) == len(set(p.sequences))
        if p.table and p.command == "pose" and not p.table_column:
            t = published_table(p.table)
            assert [c for c in t.columns if c != "Avg."] == list(p.columns), name
    assert load_protocol("bonn_depth").stride == 10 and len(load_protocol("bonn_depth").sequences) == 8
    assert len(load_protocol("sintel").sequences) == 18
    assert protocol_for("tum", "pose").name == "tum_dynamic"
    assert protocol_for("tum_static", "pose").unit == "m"
    assert protocol_for("bonn", "depth").name == "bonn_depth"
    assert protocol_for("hololens", "pose").dataset == "deepvideomvs"
    with pytest.raises(InputError, match="not 'depth'"):
        protocol_for("tum_static", "depth")
