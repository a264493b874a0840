"""Every documented viewer command binds 127.0.0.1 (the rerun CLI listens on 0.0.0.0 by default),
and no documented lerobot-dataset-viz command spawns a viewer (it would listen on 0.0.0.0:9876)."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DOCS = [*REPO.glob("*.md"), *REPO.glob("*/*.md"), *REPO.glob("*/*/*.md"), *REPO.glob("scripts/*.sh")]
VIEWER = re.compile(r"(^|[\s/`$(])rerun\s+(?!rrd\b)(?=\S)")  # `rerun FILE`, not `rerun rrd verify` or prose


def command_lines():
    for doc in DOCS:
        if ".venv" in doc.parts:
            continue
        for n, line in enumerate(doc.read_text().splitlines(), 1):
            yield doc, n, line


def test_every_documented_viewer_binds_localhost():
    viewers = [(d, n, ln) for d, n, ln in command_lines() if VIEWER.search(ln) and (".rrd" in ln or "--" in ln)]
    assert len(viewers) >= 3  # README, eval/README, demo.sh
    bad = [f"{d.relative_to(REPO)}:{n}: {ln.strip()}" for d, n, ln in viewers if "--bind 127.0.0.1" not in ln]
    assert not bad, bad


def test_documented_dataset_viz_writes_a_file_instead_of_spawning_a_viewer():
    viz = [(d, n, ln) for d, n, ln in command_lines() if re.match(r"\s*lerobot-dataset-viz\s", ln)]
    assert viz
    assert all("--save 1" in ln and "--output-dir" in ln for _, _, ln in viz), viz
