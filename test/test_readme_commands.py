"""
The README's tool command blocks run literally, as a new user would type them.

The README is parsed at test time (others edit it too). The ```bash blocks of the sections in
``RUN_SECTIONS`` run in order, in one shell (a user's terminal session), in a copy of the
project (symlinks to this checkout's files, ``.venv`` and ``install/``) whose ``../shared`` is
a 12-frame cut of the real shared folder: the same paths, names, topics and the real
MobileNetV2, so the commands are the README's own, only the inputs are small.

Not run: the set-up commands of "Quick start" (they are what this suite runs in), the node's
``ros2 run`` forms (``ros2cli`` is not on PyPI), and ``docs/results.md``, whose commands take
minutes to an hour on the full shared data; for those only the scripts and files they name are
checked to exist.
"""

from __future__ import annotations

import os
from pathlib import Path
import re
import subprocess

from conftest import REPO, require_shared
import cv2
from node_support import LOCAL_DDS, new_domain
import pytest

from vdna_pr_ros.io import read_image_file, write_image_bag
from vdna_pr_ros.io.sources import list_image_files

FRAMES = 12
T0 = 1_600_000_000 * 10**9
PERIOD = 250_000_000


def section_blocks(readme: str, heading: str) -> list[str]:
    """Return the ```bash blocks between ``## heading`` and the next ``## `` heading."""
    match = re.search(rf'^## {re.escape(heading)}\s*$(.*?)(?=^## |\Z)', readme, re.M | re.S)
    assert match, f'README has no "## {heading}" section'
    return re.findall(r'^```bash\n(.*?)^```', match.group(1), re.M | re.S)


def small_shared(root: Path) -> Path:
    """Lay out ``root/shared`` like ../shared, with the first frames of each walk."""
    shared = root / 'shared'
    (shared / 'models').mkdir(parents=True)
    onnx = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    (shared / 'models' / onnx.name).symlink_to(onnx)
    walks = {}
    for walk in ('day_left', 'day_right'):
        folder = shared / 'data' / 'gardens_point' / walk
        folder.mkdir(parents=True)
        files = list_image_files(require_shared('data', 'gardens_point', walk))[:FRAMES]
        for f in files:
            (folder / f.name).symlink_to(f)
        walks[walk] = [read_image_file(f) for f in files]
    bags = shared / 'data' / 'bags'
    stamped = lambda frames: [(T0 + i * PERIOD, f) for i, f in enumerate(frames)]  # noqa
    small = [cv2.resize(f, (320, 180), interpolation=cv2.INTER_AREA)
             for f in walks['day_right']]
    write_image_bag(bags / 'gardens_point_day_right', stamped(small), storage='sqlite3')
    write_image_bag(bags / 'gardens_point_day_left', stamped(walks['day_left']),
                    compressed=True, storage='mcap')
    return shared


def project_copy(root: Path) -> Path:
    """``root/vdna_pr_ros``: symlinks to every top-level entry of this checkout."""
    proj = root / 'vdna_pr_ros'
    proj.mkdir()
    for entry in REPO.iterdir():
        if entry.name not in ('.git', 'build', 'log'):
            (proj / entry.name).symlink_to(entry)
    return proj


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp('readme')
    small_shared(root)
    return project_copy(root)


#: README sections whose ```bash blocks run, in this order (the order of the README).
RUN_SECTIONS = ('Offline tools', 'Your own data', 'Maps and stores')
BLOCKS = [block for heading in RUN_SECTIONS
          for block in section_blocks((REPO / 'README.md').read_text(), heading)]


def test_offline_section_has_commands():
    assert BLOCKS and any('vdna-pr-' in block for block in BLOCKS)
    assert 'source scripts/env.sh' in BLOCKS[0], 'the first block must set the tools up'


def test_offline_blocks_run_literally(workspace):
    """All blocks in order, in one shell, as a user pastes them into one terminal."""
    # A clean login-like environment: nothing of this test process's venv or PYTHONPATH.
    env = {k: v for k, v in os.environ.items()
           if k not in ('VIRTUAL_ENV', 'PYTHONPATH', 'AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH')}
    env['PATH'] = os.pathsep.join(p for p in env.get('PATH', '').split(os.pathsep)
                                  if '.venv' not in p)
    # a block may start the node and play a bag into it: on this test's own DDS domain
    env.update(LOCAL_DDS, ROS_DOMAIN_ID=str(new_domain()))
    # Every command runs (no `set -e`), and each failing one is named: the criterion is that
    # none is missing (`command not found`) and none dies in a traceback; a tool that refuses
    # its input says so in one `ERROR:` line.
    script = 'trap \'echo "README command failed: $BASH_COMMAND"\' ERR\n' + '\n'.join(
        f'echo "== README block {i}"\n{block}' for i, block in enumerate(BLOCKS))
    done = subprocess.run(['bash', '-c', script], cwd=workspace, env=env, text=True,
                          capture_output=True, timeout=1500)
    out = done.stdout + done.stderr
    assert 'command not found' not in out, out
    assert 'Traceback' not in out, out
    assert out.count('== README block') == len(BLOCKS), out
    failed = [line for line in out.splitlines() if line.startswith('README command failed')]
    errors = [line for line in out.splitlines() if line.startswith('ERROR:')]
    assert len(errors) >= len(failed) - failed.count('README command failed: kill -INT $!'), out
    # the commands of this sections (set-up, tools, your own data) all succeed
    for produced in ('calib.pt', 'vdna.pt', 'out.json', 'plots/recall_at_n.png'):
        assert (workspace / produced).is_file(), f'{produced} not written:\n{out}'
    if any('vdna-pr-demo' in block for block in BLOCKS):
        assert 'live Recall@1' in out, out
    if any('vdna-pr-play' in block for block in BLOCKS):
        assert 'done: 12 images' in out, out


def test_results_commands_name_existing_files():
    """Every bench script, config file and doc image docs/results.md names exists."""
    text = (REPO / 'docs' / 'results.md').read_text()
    named = set(re.findall(r'\b((?:bench|config|encoders)/[\w./-]+\.(?:py|yaml|pt))', text))
    named |= {f'docs/{m}' for m in re.findall(r'\]\((img/[\w.-]+)\)', text)}
    assert any(n.startswith('bench/') for n in named), named
    missing = sorted(n for n in named if not (REPO / n).is_file())
    assert not missing, f'docs/results.md names files that do not exist: {missing}'
