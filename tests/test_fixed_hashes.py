"""Refactors change nothing: the frames, labels, detections and processed images of a fixed set
of scenes (tools/fixed_set_hashes.py) hash as they did when tests/data/fixed_set_hashes.json was
written (before the eval/ restructure of issue 17; the restructure changed none of them). A
change that moves a number on purpose regenerates the file in the same commit and says why:
since then only the restored detections (wiener, and auto above the dynamic range) changed,
when the anchor-proximity post-filter stopped being a default that no other method got."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_fixed_set_hashes_unchanged():
    spec = importlib.util.spec_from_file_location("fixed_set_hashes",
                                                  ROOT / "tools" / "fixed_set_hashes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    want = json.loads((ROOT / "tests" / "data" / "fixed_set_hashes.json").read_text())
    got = mod.fixed_set_hashes()
    assert got.keys() == want.keys()
    diff = {f"{case}/{k}" for case in want for k in want[case] if got[case].get(k) != want[case][k]}
    assert not diff, f"changed: {sorted(diff)}"
