import json

from vismpc.evaluate.report import write_report


def test_a_report_is_json_beside_markdown_with_no_temporary_files_left(tmp_path, capsys):
    write_report(tmp_path / "sub" / "bench", {"mode": "quick", "x": [1.5, 2]}, "# table\n")
    assert json.loads((tmp_path / "sub" / "bench.json").read_text()) == {"mode": "quick", "x": [1.5, 2]}
    assert (tmp_path / "sub" / "bench.md").read_text() == "# table\n"
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["bench.json", "bench.md"]
    assert "# table" in capsys.readouterr().out
    write_report(tmp_path / "sub" / "bench", {"mode": "full"}, "# again\n", echo=False)  # overwrites in place
    assert json.loads((tmp_path / "sub" / "bench.json").read_text()) == {"mode": "full"}
    assert capsys.readouterr().out == ""
