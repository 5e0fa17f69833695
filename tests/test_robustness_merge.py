"""`mpc-clone robustness-merge` (workflows/robustness_merge.py): sweeps run in parts make the sweep
run whole, cell for cell; parts of different sweeps, a plant in two parts and a file that is not
a sweep are one line and exit 2, with nothing written."""

from __future__ import annotations

import json

import pytest

from mpc_clone.workflows.cli import main

TINY = ["--episodes", "3", "--steps", "12", "--workers", "1"]


def _sweep(tmp_path, name, *flags, seed="3"):
    out = tmp_path / f"{name}.json"
    assert main(["robustness", *TINY, "--seed", seed, *flags, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    d = tmp_path_factory.mktemp("parts")
    a = _sweep(d, "a", "--axes", "delay_steps", "--levels", "delay_steps=1", "--presets", "realistic")
    b = _sweep(d, "b", "--axes", "payload_rel", "--levels", "payload_rel=0.2", "--presets", "none")
    whole = _sweep(d, "whole", "--axes", "payload_rel,delay_steps", "--levels", "payload_rel=0.2",
                   "--levels", "delay_steps=1", "--presets", "none,realistic")  # fmt: skip
    return d, a, b, whole


def test_the_parts_merge_into_the_sweep_run_whole(parts, capsys):
    d, a, b, whole = parts
    out, fig = d / "merged.json", d / "merged.png"
    assert main(["robustness-merge", str(a), str(b), "--out", str(out), "--figure", str(fig)]) == 0
    text = capsys.readouterr().out
    assert "4 plants from 2 parts" in text and "payload_rel=0.2" in text
    merged, ran = json.loads(out.read_text()), json.loads(whole.read_text())
    # the nominal plant first, then the axes and presets in the order the parts name them
    assert [c["name"] for c in merged["cells"]] == ["none", "delay_steps=1", "payload_rel=0.2", "realistic"]
    by_name = {c["name"]: c for c in ran["cells"]}
    for cell in merged["cells"]:
        for controller, r in cell["results"].items():
            assert r["final_error_m"] == by_name[cell["name"]]["results"][controller]["final_error_m"]
            assert r["success_rate"] == by_name[cell["name"]]["results"][controller]["success_rate"]
    assert [p["file"] for p in merged["settings"]["parts"]] == [str(a), str(b)]
    parts_wall = sum(json.loads(p.read_text())["wall_time_s"] for p in (a, b))
    assert merged["wall_time_s"] == pytest.approx(parts_wall)
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a merged sweep is a part too: its parts are listed, not the merged file
    c = _sweep(d, "c", "--axes", "payload_rel", "--levels", "payload_rel=0.3", "--presets", "")
    again = d / "again.json"
    assert main(["robustness-merge", str(out), str(c), "--out", str(again)]) == 0
    more = json.loads(again.read_text())
    assert [p["file"] for p in more["settings"]["parts"]] == [str(a), str(b), str(c)]
    assert [x["name"] for x in more["cells"]] == ["none", "delay_steps=1", "payload_rel=0.2", "payload_rel=0.3",
                                                  "realistic"]  # fmt: skip
    capsys.readouterr()
    # one saved sweep alone is shown again
    assert main(["robustness-merge", str(whole)]) == 0
    assert "4 plants from 1 parts" in capsys.readouterr().out


def _edited(tmp_path, source, name, edit):
    payload = json.loads(source.read_text())
    edit(payload)
    p = tmp_path / name
    p.write_text(json.dumps(payload))
    return p


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d, a, b: [a, a], "a.json is given twice"),
        (lambda d, a, b: [a, _edited(d, a, "copy.json", lambda p: None)], "plant delay_steps=1 is in "),
        (lambda d, a, b: [a, _edited(d, b, "seed.json", lambda p: p["settings"].update(seed=4))],
         "is not a part of the sweep of"),
        (lambda d, a, b: [a, _edited(d, b, "obs.json", lambda p: p["settings"]["controllers"][0].update(expert="x"))],
         "controller expert differs in expert"),
        (lambda d, a, b: [a, _edited(d, b, "rename.json", _rename)], "controllers ['e'] vs ['expert']"),
        (lambda d, a, b: [_edited(d, b, "lost.json", lambda p: p["cells"][0]["results"].clear())],
         "cell none has results of [], not of ['expert']"),
        (lambda d, a, b: [_edited(d, a, "sa.json", _sha("a")), _edited(d, b, "sb.json", _sha("b"))],
         "controller expert is another policy (fingerprint bbbb"),
        (lambda d, a, b: [_edited(d, a, "sa.json", _sha("a")), b], None),  # one side without: location only
        (lambda d, a, b: [a, d / "missing.json"], "no such sweep file"),
        (lambda d, a, b: [_write(d, "bad.json", "{not json")], "not a sweep's JSON"),
        (lambda d, a, b: [_write(d, "other.json", '{"command": "evaluate"}')], "not the JSON of `mpc-clone robustness"),
    ],
)
def test_parts_of_other_sweeps_are_one_line_and_nothing_written(parts, make, message, tmp_path, capsys):
    d, a, b, _whole = parts
    files = make(tmp_path, a, b)
    out = tmp_path / "merged.json"
    if message is None:
        assert main(["robustness-merge", *map(str, files), "--out", str(out)]) == 0
        return
    assert main(["robustness-merge", *map(str, files), "--out", str(out)]) == 2
    text = " ".join(capsys.readouterr().out.split())
    assert message in text and "Traceback" not in text, text
    assert not out.exists()


def _sha(char):
    def edit(payload):
        payload["settings"]["controllers"][0]["fingerprint"] = char * 64

    return edit


def _rename(payload):
    payload["settings"]["controllers"][0]["name"] = "e"
    for cell in payload["cells"]:
        cell["results"]["e"] = cell["results"].pop("expert")


def _write(d, name, text):
    p = d / name
    p.write_text(text)
    return p


def test_an_existing_out_or_a_part_as_out_is_refused(parts, tmp_path, capsys):
    _d, a, b, _whole = parts
    assert main(["robustness-merge", str(a), str(b), "--out", str(a)]) == 2
    assert "pass --overwrite" in capsys.readouterr().out
    assert main(["robustness-merge", str(a), str(b), "--out", str(a), "--overwrite"]) == 2
    assert "is one of the parts" in capsys.readouterr().out
    assert json.loads(a.read_text())["cells"][0]["name"] == "delay_steps=1"  # the part is as it was
