"""benchmarks/dataset_fingerprint.py: a dataset's per-episode hashes, and a regeneration compared
with them episode by episode (what reproduces across CPU kinds, issue 25 item 10)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))
_spec = importlib.util.spec_from_file_location("dataset_fingerprint", BENCH / "dataset_fingerprint.py")
fp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fp)

CONFIG = {"format": 1, "tasks": ["press_bottle", "assemble_gears"], "episodes_per_task": 2, "seed": 0,
          "policy": "expert", "action_noise_m": 0.012, "action_noise_mode": "held", "corrective_share": 0.5}


def _dataset(root: Path, content: dict[int, str], seeds: dict[int, int] | None = None) -> Path:
    (root / ".fvla" / "episodes").mkdir(parents=True)
    (root / ".fvla" / "generate.json").write_text(json.dumps(CONFIG))
    for k, digest in content.items():
        task = "press_bottle" if k < 2 else "assemble_gears"
        (root / ".fvla" / "episodes" / f"episode_{k:06d}.json").write_text(json.dumps({
            "episode_index": k, "task_name": task, "seed": (seeds or {}).get(k, k), "length": 90 + k,
            "data_content_sha256": digest, "videos": {"left": {"path": "x.mp4", "sha256": f"v{k}"}}}))
    return root


def test_a_regeneration_is_compared_episode_by_episode(tmp_path, capsys):
    ref = _dataset(tmp_path / "ref", {0: "a", 1: "b", 2: "c", 3: "d"})
    fp.main([str(ref), "--out", str(tmp_path / "fp.json")])
    doc = json.loads((tmp_path / "fp.json").read_text())
    assert doc["complete"] is False and len(doc["episodes"]) == 4 and doc["cpu"]
    assert doc["command"].endswith("--out DIR --action-noise 0.012 --corrective-share 0.5")
    new = _dataset(tmp_path / "new", {0: "a", 1: "b", 2: "c", 3: "other"}, seeds={3: 7})
    r = fp.main([str(new), "--compare", str(tmp_path / "fp.json")])
    assert (r["compared"], r["content_identical"], r["videos_identical"]) == (4, 3, 4)
    assert r["per_task"]["assemble_gears"] == {"compared": 2, "content_identical": 1, "other_demonstration": 1,
                                               "videos_identical": 2}
    assert r["differing"] == [{"episode": 3, "task": "assemble_gears", "seed": [3, 7], "frames": [93, 93]}]
    assert "assemble_gears: 1 / 2 identical, 1 another demonstration" in capsys.readouterr().out


def test_other_settings_or_no_dataset_are_refused(tmp_path):
    ref = _dataset(tmp_path / "ref", {0: "a"})
    fp.main([str(ref), "--out", str(tmp_path / "fp.json")])
    other = _dataset(tmp_path / "other", {0: "a"})
    (other / ".fvla" / "generate.json").write_text(json.dumps({**CONFIG, "seed": 5}))
    with pytest.raises(SystemExit, match="different settings"):
        fp.main([str(other), "--compare", str(tmp_path / "fp.json")])
    with pytest.raises(SystemExit, match="not a dataset made by fvla_drake.data.generate"):
        fp.main([str(tmp_path / "empty"), "--out", str(tmp_path / "x.json")])
