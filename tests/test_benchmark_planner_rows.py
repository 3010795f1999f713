"""The Table 1 benchmark's planner rows (issue 41): `ROW/VARIANT` rows are reported beside the
paper's, with the paper's column of the row they extend and the claims tested on them apart."""

import copy
import json
from pathlib import Path

from bench_loader import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def load_script():
    return load_benchmark("paper/video_push")


def test_variant_rows_get_the_paper_column_and_their_own_claims():
    bench = load_script()
    res = json.loads((ROOT / "results/video_push.json").read_text())
    res["planner_rows"] = ["icem_reach"]
    for key in ("pushing", "multi_objective"):
        rows = res[key]["rows"]
        for name in [n for n in rows if "/" not in n]:  # the paper's rows, copied as the variant's
            rows[f"{name}/icem_reach"] = copy.deepcopy(rows[name])
    # the variant's SNA pushes further than the paper's row, so its claim line differs
    res["pushing"]["rows"]["dna_expected/icem_reach"]["improvement_px"] = [12.5, 3.0]
    text = bench.markdown(res)
    assert "| dna_expected/icem_reach | " in text
    assert text.count(bench.PAPER["dna_expected"]) >= 2  # the paper's figure beside both rows
    claims = text.split("### The same claims with the rows planned by `icem_reach` (ours)")
    assert len(claims) == 2
    assert "gains >= 8.3 px (the paper's Table 1) from the paper's start distance: holds on the means here (12.50" \
        in claims[1]
    assert "Rows `ROW/icem_reach` (ours, issue 41)" in text


def test_registration_push_reports_a_subset_of_its_rows():
    """Table 3 with `--rows` (e.g. a second seed's new rows only): the tables and the claims the rows
    can tell, and no claim about rows it does not have."""
    bench = load_benchmark("paper/registration_push")
    res = json.loads((ROOT / "results/registration_push.json").read_text())
    for key in ("long", "short"):
        res[key]["rows"] = {k: v for k, v in res[key]["rows"].items() if k.endswith("/icem_reach")}
    res["rows_subset"] = sorted(res["long"]["rows"])
    res["claims"] = bench.claims(res)
    assert not any(c.startswith("Long pushes: registration > MIL") for c in res["claims"])
    assert any(c.startswith("With icem_reach (ours): registration > MIL > propagation") for c in res["claims"])
    text = bench.markdown(res)
    assert "**Rows run**: only mil/icem_reach, oracle/icem_reach" in text
    assert "| propagation | " not in text and "| propagation/icem_reach | " in text
