"""The human-audit tooling: seeded sampling, self-contained case pages, the paper's scores."""

import csv
import re
import subprocess
import sys

import pytest

from conftest import REPO
from empire.annotate.audit import (
    CRITERIA,
    SheetError,
    audit_report,
    case_frames,
    read_sheet,
    sample_cases,
)


def _windows():
    # 3 parts; part1 has 3 episodes with 2 windows each, part2 only 2 episodes.
    out = []
    for part, episodes in (("part1", 3), ("part2", 2), ("test", 3)):
        for e in range(episodes):
            for k in range(2):
                out.append({"window_id": f"{part}/t/{e}:{150 * k}", "split": part, "recording": f"{part}/t/{e}.hdf5",
                            "episode": 0})
    return out


def test_sampling_is_seeded_per_part_and_one_window_per_episode():
    cases = sample_cases(_windows(), ("part1", "part2"), per_part=20)
    assert [c["split"] for c in cases].count("part1") == 3 and [c["split"] for c in cases].count("part2") == 2
    assert len({(c["recording"], c["episode"]) for c in cases}) == len(cases)
    assert all(c["split"] != "test" for c in cases)
    assert sample_cases(_windows(), ("part1", "part2")) == cases
    assert case_frames(300) == [300, 350, 400, 450]


def _sheet(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["case", "window_id", "split", *CRITERIA, "notes"])
        for r in rows:
            w.writerow(r)


def test_scores_follow_the_paper(tmp_path):
    sheet = tmp_path / "sheet.csv"
    _sheet(sheet, [
        ["001", "a", "part1", 5, 4, 5, 5, 5, 5, ""],  # C 4.5, P 5: usable
        ["002", "b", "part1", 3, 5, 4, 4, 4, 4, ""],  # C 4.0, P 4: usable
        ["003", "c", "part2", 5, 5, 4, 3, 4, 4, "one step missing"],  # C 5, P 3.75: not usable
    ])
    report = audit_report(*read_sheet(sheet))
    assert report["per_part"]["part1"] == pytest.approx({"cases": 2, "caption": 4.25, "plan": 4.5, "overall": 4.375,
                                                         "usable_rate": 1.0})
    assert report["per_part"]["part2"]["usable_rate"] == 0.0
    assert report["overall"]["caption"] == pytest.approx((4.5 + 4 + 5) / 3)
    assert report["overall"]["overall"] == pytest.approx(((4.5 + 5) / 2 + (4 + 4) / 2 + (5 + 3.75) / 2) / 3)
    assert report["overall"]["usable_rate"] == pytest.approx(2 / 3)
    assert report["criteria"]["caption_grounding"] == pytest.approx(13 / 3)
    _sheet(sheet, [["001", "a", "part1", 5, "", 5, 5, 5, 5, ""]])
    with pytest.raises(SheetError, match="case 001 has caption_hand_attribution=''"):
        read_sheet(sheet)


def test_sample_and_score_commands(tmp_path, annotated_dataset, synthetic_root):
    cmd = [REPO / "jobs" / "audit.py", "sample", "--annotated", annotated_dataset, "--data-root", synthetic_root,
           "--out", tmp_path / "audit", "--per-part", "2", "data.train_splits=[part1]"]  # an override picks the parts
    done = subprocess.run([sys.executable, *map(str, cmd)], capture_output=True, text=True, timeout=600, cwd=REPO,
                          check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "2 cases {'part1': 2}" in done.stdout  # the parts named by the override only (the preset has five)
    pages = sorted((tmp_path / "audit" / "cases").glob("*.html"))
    assert len(pages) == 2
    page = pages[0].read_text()
    assert len(re.findall(r'src="data:image/jpeg;base64,', page)) == 4  # self-contained
    assert "&lt;cot&gt;1." in page and "Left hand:" in page
    rows = list(csv.DictReader(open(tmp_path / "audit" / "sheet.csv")))
    assert len(rows) == 2 and all(r["split"] == "part1" for r in rows)
    for r in rows:
        r.update({c: "4" for c in CRITERIA})
    with open(tmp_path / "audit" / "sheet.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    done = subprocess.run([sys.executable, str(REPO / "jobs" / "audit.py"), "score", "--sheet",
                           str(tmp_path / "audit" / "sheet.csv")], capture_output=True, text=True, timeout=120,
                          cwd=REPO, check=False)
    assert done.returncode == 0, done.stderr
    assert re.search(r"overall\s+4\.00\s+4\.00\s+4\.00\s+100\.0%", done.stdout)
