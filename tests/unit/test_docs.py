"""The docs hold: the Python examples of docs/scenarios.md run as written (from the repository
root), every relative link points into the repository, and the design copies are the design."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from formation.scenario import loads
from tests.conftest import ROOT

pytestmark = pytest.mark.timeout(120)

PAGE = ROOT / "docs" / "scenarios.md"


def blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", PAGE.read_text(), flags=re.S)


def test_the_library_example_runs_and_plans(tmp_path):
    code = blocks("python")[0]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=100, env=env)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("ok ") and any(line.startswith("rectangle ") for line in lines), out.stdout
    assert lines[-1].startswith("ok ") and "first solution after" in lines[-1], out.stdout


def test_the_recording_example_reads_a_plans_recording(tmp_path):
    from launcher.cli import main

    rrd = tmp_path / "p.rrd"
    assert main(["plan", str(ROOT / "scenarios" / "open_field.toml"), "--rrd", str(rrd), "--png", str(tmp_path / "p.png")]) == 0
    code = blocks("python")[1].replace("runs/narrow_passage-astar.rrd", str(rrd))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=100, env=env)
    assert out.returncode == 0 and "/plan/" in out.stdout, out.stderr


def test_the_define_example_is_a_valid_library():
    text = "[world]\nbounds = [[0, 0], [30, 30]]\n[team]\nn = 4\n" + blocks("toml")[0] + "[mission]\nstart = [5, 5]\ngoal = [25, 25]\n"
    sc = loads(text, "define.toml")
    assert [f.name for f in sc.library] == ["circle", "column", "column_ns", "file_diag"]
    ns = sc.library[2].offsets
    assert abs(ns[:, 0]).max() < 1e-4 and abs(ns[:, 1]).max() > 2.0  # single file along y


def test_every_relative_link_in_the_docs_points_to_a_file_in_the_repository():
    # the README and runtime.md sent users to ../shared/design/, which a clone does not have
    pages = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").rglob("*.md"))]
    broken = []
    for page in pages:
        text = page.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if not path.exists() or ROOT.resolve() not in path.parents:
                broken.append(f"{page.relative_to(ROOT)}: {target}")
        broken += [f"{page.relative_to(ROOT)}: `{m}`" for m in re.findall(r"\.\./shared/[\w/.-]+", text)]
    assert not broken, broken


def test_the_design_copies_are_the_teams_design_where_the_originals_are_at_hand():
    originals = ROOT.parent / "shared" / "design"
    if not originals.is_dir():
        pytest.skip(f"the team's originals are not at {originals} (a clone elsewhere has the copies only)")
    copies = ROOT / "docs" / "design"
    have = {p.name for p in copies.glob("*.md")} - {"README.md"}  # (the copies' own index)
    want = {p.name for p in originals.glob("*.md")}
    assert have == want, f"docs/design/ has {sorted(have)}, the originals {sorted(want)}: copy them again"
    stale = sorted(name for name in have if (copies / name).read_text() != (originals / name).read_text())
    assert not stale, f"docs/design/{stale} differ from {originals}: copy them again"
