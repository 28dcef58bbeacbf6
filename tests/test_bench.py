"""`taskprio bench --quick` runs without pink or mink and marks their rows absent (no timings)."""

from __future__ import annotations

import json
import sys

import pytest

from taskprio.bench import main

REQUIRED = {"name", "median_us", "p90_us", "peer", "peer_median_us", "speedup"}


def test_quick_json_without_peers(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for name in ("pink", "mink"):
        monkeypatch.setitem(sys.modules, name, None)  # find_spec then reports it missing
    assert main(["--quick", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["rows"]
    names = {r["name"] for r in rows}
    assert any(n.startswith("panda pose>elbow>posture") for n in names)
    assert any(n.startswith("talos") for n in names) and any(n.startswith("g1") for n in names)
    assert any(n.startswith("snake7") for n in names)
    assert any(n.startswith("talos fixed torque 4 levels") for n in names)
    assert any(n.startswith("panda torque osc+posture") for n in names)
    for r in rows:
        assert REQUIRED <= set(r)
        assert r["peer_median_us"] is None and r["speedup"] is None
        if r["level"] == "torque":
            assert r["peer"] == "none" and "no torque-level peer" in r["peer_status"]
        else:
            assert r["peer"] in ("pink", "mink")
            assert "not installed" in r["peer_status"]
        assert r["median_us"] > 0 and r["p90_us"] >= r["median_us"]
        assert r["ref_median_us"] > 0
        # the shipped Stack computes what it computes on the reference resolver
        assert r["ref_max_diff"] < 1e-9
    assert out["memory"]["peak_rss_mib"] > 0


def test_table_output(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--quick", "--no-peers"]) == 0
    text = capsys.readouterr().out
    assert "panda pose>posture" in text and "absent" in text and "peak RSS" in text
