"""
Maps travel: a map names its model by file name and content hash, not by the path it was built at.

Built with the real MobileNetV2 at one path, the map is used with a copy at another path (given,
or found by the documented search), and refused in one line for a different model; by the
tools (vdna-pr-eval) and by the node.
"""

from __future__ import annotations

import json
from pathlib import Path
import shutil

from conftest import require_shared
import cv2
from node_support import image_msgs, new_domain, run_node_until_exit, RunningNode
import pytest

from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.model_search import MODEL_PATH_ENV

NAME = 'mobilenet_v2_1.0_224.onnx'
FRAMES = range(10, 130, 10)  # 12 Nordland summer frames (the training domain), 64x32


def frames(dest: Path) -> Path:
    """Copy a few Nordland summer frames to ``dest`` (an image folder)."""
    src = require_shared('data', 'nordland_64x32', 'summer')
    dest.mkdir()
    for n, i in enumerate(FRAMES):
        shutil.copy(src / f'images-{i:05d}.png', dest / f'images-{n:05d}.png')
    return dest


def other_model(src: Path, dest: Path) -> Path:
    """Write a copy of ``src`` with one weight byte changed: a loadable, different model."""
    data = bytearray(src.read_bytes())
    data[len(data) // 2] ^= 0x01  # deep in the weights: still a valid graph
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_bytes(bytes(data))
    return dest


@pytest.fixture(scope='module')
def built(tmp_path_factory) -> dict:
    """Build a map with the model at ``a/``, then move the model away from there."""
    root = tmp_path_factory.mktemp('portable')
    model = require_shared('models', NAME)
    first = root / 'a' / NAME
    first.parent.mkdir()
    shutil.copy(model, first)
    images = frames(root / 'images')
    out = root / 'maps' / 'map.pt'
    out.parent.mkdir()
    assert map_cli.main(['--backbone', f'onnx:{first}', '--bins', '16', '--seq-len', '2',
                         '--map-source', str(images), '--out', str(out)]) == 0
    recorded = MapDatabase.load(out).descriptor_config
    assert recorded['backbone']['weights'] == str(first)
    moved = root / 'b' / NAME
    moved.parent.mkdir()
    first.rename(moved)  # the recorded path no longer exists (another machine)
    return {'root': root, 'map': out, 'images': images, 'moved': moved,
            'id': recorded['backbone_id']}


def evaluate(built: dict, *extra: str) -> int:
    """Run vdna-pr-eval on the saved map with the map's frames as queries."""
    out = built['root'] / 'r.json'
    code = eval_cli.main(['--map', str(built['map']), '--query-source', str(built['images']),
                          '--tolerance-frames', '0', '--json', str(out), *extra])
    if code == 0:  # the map's own frames as queries: each finds its entry among the top 5
        results = json.loads(out.read_text())
        assert results['counts']['queries'] == len(FRAMES) - 1
        assert results['recall']['all_queries']['5'] == 1.0
    return code


def test_copy_at_another_path_is_accepted(built, capsys):
    """``--backbone`` naming the same model elsewhere is no settings conflict."""
    assert evaluate(built, '--backbone', f'onnx:{built["moved"]}') == 0, capsys.readouterr().err


def test_model_found_by_name_and_hash_in_the_search_path(built, capsys, caplog, monkeypatch):
    """Without --backbone the map's model is found in $VDNA_PR_MODEL_PATH (and logged)."""
    monkeypatch.delenv(MODEL_PATH_ENV, raising=False)
    assert evaluate(built) == 1
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'which is not here' in err and MODEL_PATH_ENV in err
    assert NAME in err and str(built['map'].parent) in err  # what it searched
    decoy = other_model(built['moved'], built['root'] / 'decoy' / NAME)  # same name, other hash
    monkeypatch.setenv(MODEL_PATH_ENV, f'{decoy.parent}:{built["moved"].parent}')
    with caplog.at_level('INFO', logger='vdna_pr_ros.maps.model_search'):
        assert evaluate(built) == 0, capsys.readouterr().err
    assert f'using {built["moved"]} (same name and hash)' in caplog.text


def test_model_beside_the_map_is_found(built, capsys, monkeypatch):
    """The map's own folder is searched first (a map shipped with its model)."""
    monkeypatch.delenv(MODEL_PATH_ENV, raising=False)
    beside = built['map'].parent / NAME
    shutil.copy(built['moved'], beside)
    try:
        assert evaluate(built) == 0, capsys.readouterr().err
    finally:
        beside.unlink()


def test_different_model_is_refused_in_one_line(built, capsys):
    """Another model (another hash) under --backbone: one line naming both hashes."""
    other = other_model(built['moved'], built['root'] / 'c' / NAME)
    assert evaluate(built, '--backbone', f'onnx:{other}') == 1
    err = capsys.readouterr().err
    digest = built['id'].rpartition('@')[2]
    assert err.count('\n') == 1 and 'is another model than the one' in err and digest in err
    renamed = built['root'] / 'c' / 'renamed.onnx'
    shutil.copy(built['moved'], renamed)
    assert evaluate(built, '--backbone', f'onnx:{renamed}') == 1
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and f'name the file {NAME}' in err


def node_frames(images: Path) -> list:
    """Return the map's frames as rgb8 image messages, 250 ms apart."""
    files = sorted(images.iterdir())
    return image_msgs([cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files])


def test_node_uses_a_copy_at_another_path_and_refuses_another_model(built, tmp_path,
                                                                    monkeypatch):
    """The node runs the map with the moved model (given, or found) and refuses another."""
    base = {'node.map_path': str(built['map']), 'node.qos': 'reliable'}
    with RunningNode(tmp_path, monkeypatch,
                     {**base, 'backbone.weights': str(built['moved'])}) as node:
        node.client.play(node_frames(built['images']), rate_hz=10, lockstep_after=2)
        assert node.client.wait_for_docs(len(FRAMES) - 1, timeout=120), node.log()
        doc = node.client.docs[-1]
        assert doc['candidates'] and doc['candidates'][0]['distance'] < 1e-3, doc
    monkeypatch.setenv(MODEL_PATH_ENV, str(built['moved'].parent))
    with RunningNode(tmp_path, monkeypatch, base) as node:
        assert f'using {built["moved"]} (same name and hash)' in node.log()
    other = other_model(built['moved'], built['root'] / 'node-other' / NAME)
    code, log = run_node_until_exit({**base, 'backbone.weights': str(other)}, new_domain(),
                                    tmp_path / 'refused.log')
    errors = [line for line in log.splitlines() if 'error' in line.lower()]
    assert code == 2 and len(errors) == 1 and 'is another model than the one' in errors[0], log
    assert 'Traceback' not in log
