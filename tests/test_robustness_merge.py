"""`mpc-clone robustness-merge` (workflows/robustness_merge.py): sweeps run in parts make the sweep
run whole, cell for cell, with the flags that run it whole and its parts in its settings; parts of
different sweeps, a plant in two parts, two fingerprints of one policy and a file that is not a
sweep are one line and exit 2, with nothing written."""

from __future__ import annotations

import json

import mlflow
import pytest

from mpc_clone.workflows.cli import main

TINY = ["--episodes", "3", "--steps", "12", "--workers", "1"]


def _sweep(tmp_path, name, *flags):
    out = tmp_path / f"{name}.json"
    assert main(["robustness", *TINY, "--seed", "3", *flags, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    d = tmp_path_factory.mktemp("parts")
    a = _sweep(d, "a", "--axes", "delay_steps", "--levels", "delay_steps=1", "--presets", "realistic")
    b = _sweep(d, "b", "--axes", "payload_rel", "--levels", "payload_rel=0.3,0.1", "--presets", "none")
    with pytest.MonkeyPatch.context() as mp:  # its own expert cache: the whole sweep is run, not read back
        mp.setenv("MPC_CLONE_CACHE", str(d / "cache"))
        whole = _sweep(d, "whole", "--axes", "payload_rel,delay_steps", "--levels", "payload_rel=0.1,0.3",
                       "--levels", "delay_steps=1", "--presets", "none,realistic")  # fmt: skip
    return d, a, b, whole


def test_the_parts_merge_into_the_sweep_run_whole(parts, capsys):
    d, a, b, whole = parts
    out, fig, uri = d / "merged.json", d / "merged.png", f"sqlite:///{d}/mlflow.db"
    argv = ["robustness-merge", str(a), str(b), "--out", str(out), "--figure", str(fig), "--tracking-uri", uri]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "5 plants from 2 parts" in text and "payload_rel=0.1" in text and "logged to MLflow run" in text
    merged, ran = json.loads(out.read_text()), json.loads(whole.read_text())
    # the nominal plant first, each axis's levels in level order, the presets last
    names = ["none", "delay_steps=1", "payload_rel=0.1", "payload_rel=0.3", "realistic"]
    assert [c["name"] for c in merged["cells"]] == names
    by_name = {c["name"]: c for c in ran["cells"]}
    for cell in merged["cells"]:
        for controller, r in cell["results"].items():
            assert r["final_error_m"] == by_name[cell["name"]]["results"][controller]["final_error_m"]
            assert r["success_rate"] == by_name[cell["name"]]["results"][controller]["success_rate"]
    s = merged["settings"]
    assert (s["axes"], s["levels"], s["presets"]) == ("delay_steps,payload_rel",
                                                      ["delay_steps=1", "payload_rel=0.1,0.3"], "none,realistic")
    assert [p["file"] for p in s["parts"]] == [str(a.resolve()), str(b.resolve())]
    assert s["parts"][1]["cells"] == ["none", "payload_rel=0.3", "payload_rel=0.1"]
    parts_wall = sum(json.loads(p.read_text())["wall_time_s"] for p in (a, b))
    assert merged["wall_time_s"] == pytest.approx(parts_wall)
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    client = mlflow.MlflowClient(uri)
    (run,) = client.search_runs([client.get_experiment_by_name("robustness").experiment_id])
    assert run.data.tags["parts"] == "2" and json.loads(run.data.params["levels"]) == s["levels"]
    assert run.data.metrics["payload_rel_0.1/expert/success_0.01"] == merged["cells"][2]["results"]["expert"][
        "success_rate"]["0.01"]  # fmt: skip
    # a merged sweep is a part too: its parts are listed, not the merged file
    c = _sweep(d, "c", "--axes", "payload_rel", "--levels", "payload_rel=0.2", "--presets", "")
    again = d / "again.json"
    assert main(["robustness-merge", str(out), str(c), "--out", str(again)]) == 0
    more = json.loads(again.read_text())
    assert [p["file"] for p in more["settings"]["parts"]] == [str(p.resolve()) for p in (a, b, c)]
    assert [x["name"] for x in more["cells"]] == names[:3] + ["payload_rel=0.2"] + names[3:]
    capsys.readouterr()
    # without the episodes: every figure of the table, and it merges again
    small = d / "small.json"
    assert main(["robustness-merge", str(a), str(b), "--no-episodes", "--out", str(small)]) == 0
    kept = json.loads(small.read_text())
    for x, y in zip(kept["cells"], merged["cells"], strict=True):
        for name, r in x["results"].items():
            full = y["results"][name]
            assert "final_error_m" not in r and r == {k: v for k, v in full.items() if k != "final_error_m"}
    assert main(["robustness-merge", str(small), str(c), "--out", str(d / "small_again.json")]) == 0
    capsys.readouterr()
    # one saved sweep alone is shown again, its JSON unchanged
    same = d / "same.json"
    assert main(["robustness-merge", str(whole), "--out", str(same)]) == 0
    assert "5 plants from 1 part;" in capsys.readouterr().out
    assert json.loads(same.read_text()) == ran


def _edited(tmp_path, source, name, edit):
    payload = json.loads(source.read_text())
    edit(payload)
    p = tmp_path / name
    p.write_text(json.dumps(payload))
    return p


def _fingerprint(char):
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


def _set(path, value):
    """An edit setting the field at ``path`` (keys and indices) of a payload to ``value``."""

    def edit(payload):
        node = payload
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return edit


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d, a, b: [a, a], "a.json is given twice"),
        (lambda d, a, b: [a, _edited(d, a, "copy.json", lambda p: None)], "plant delay_steps=1 is in "),
        (lambda d, a, b: [a, _edited(d, b, "seed.json", _set(["settings", "seed"], 4))],
         "is not a part of the sweep of"),
        (lambda d, a, b: [a, _edited(d, b, "seed.json", _set(["settings", "seed"], 4))], "seed 4 vs 3"),
        (lambda d, a, b: [a, _edited(d, b, "site.json", _set(["settings", "site"], "hand"))], "site 'hand' vs"),
        (lambda d, a, b: [a, _edited(d, b, "obs.json", _set(["settings", "controllers", 0, "expert"], "x"))],
         "controller expert differs in expert"),
        (lambda d, a, b: [a, _edited(d, b, "rename.json", _rename)], "controllers ['e'] vs ['expert']"),
        (lambda d, a, b: [_edited(d, a, "fa.json", _fingerprint("a")), _edited(d, b, "fb.json", _fingerprint("b"))],
         "controller expert is another policy (fingerprint bbbb"),
        # fingerprints are compared over all parts, not only with the first one's
        (lambda d, a, b: [a, _edited(d, b, "fa.json", _fingerprint("a")),
                          _edited(d, _sweep(d, "c", "--axes", "", "--presets", "mild"), "fc.json", _fingerprint("c"))],
         "controller expert is another policy (fingerprint cccc"),
        (lambda d, a, b: [_edited(d, b, "lost.json", lambda p: p["cells"][0]["results"].clear())],
         "cell none has results of [], not of ['expert']"),
        (lambda d, a, b: [_edited(d, b, "axis.json", _set(["cells", 1, "axis"], "wind"))], "unknown axis 'wind'"),
        (lambda d, a, b: [_edited(d, b, "x.json", _set(["cells", 1, "x"], None))], "has no level magnitude x"),
        (lambda d, a, b: [_edited(d, b, "ctl.json", _set(["settings", "controllers"], {"expert": 1}))],
         "no list of named controllers"),
        (lambda d, a, b: [_edited(d, b, "wall.json", _set(["wall_time_s"], "long"))], "is not a number of seconds"),
        (lambda d, a, b: [a, d / "missing.json"], "no such sweep file"),
        (lambda d, a, b: [_write(d, "bad.json", "{not json")], "not a sweep's JSON"),
        (lambda d, a, b: [_write(d, "other.json", '{"command": "evaluate"}')], "not the JSON of `mpc-clone robustness"),
    ],
)
def test_parts_of_other_sweeps_are_one_line_and_nothing_written(parts, make, message, tmp_path, capsys):
    d, a, b, _whole = parts
    files = make(tmp_path, a, b)
    out = tmp_path / "merged.json"
    assert main(["robustness-merge", *map(str, files), "--out", str(out)]) == 2
    text = " ".join(capsys.readouterr().out.split())
    assert message in text and "Traceback" not in text, text
    assert not out.exists()


def test_one_fingerprint_is_kept_where_only_some_parts_record_it(parts, tmp_path):
    _d, a, b, _whole = parts
    out = tmp_path / "merged.json"
    assert main(["robustness-merge", str(a), str(_edited(tmp_path, b, "fb.json", _fingerprint("b"))),
                 "--out", str(out)]) == 0  # fmt: skip
    assert json.loads(out.read_text())["settings"]["controllers"][0]["fingerprint"] == "b" * 64


def test_a_part_as_out_is_refused_before_overwrite_is_offered(parts, capsys):
    _d, a, b, _whole = parts
    for extra in ([], ["--overwrite"]):
        assert main(["robustness-merge", str(a), str(b), "--out", str(a), *extra]) == 2
        assert "is one of the parts" in capsys.readouterr().out
    assert json.loads(a.read_text())["cells"][0]["name"] == "delay_steps=1"  # the part is as it was
