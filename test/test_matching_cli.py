"""vdna-pr-map / vdna-pr-eval with the matching stage: statistics, precision, thresholds."""

import json

import cv2
import pytest

from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.cli.demo import synthetic_route
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_record import calibrated_ratio, stored_statistics

TINY = ['--backbone', 'tiny-random', '--bins', '16', '--batch-size', '8', '--seq-len', '3']


def _folders(tmp_path, n=40):
    first, second = synthetic_route(n, seed=3)
    out = []
    for name, frames in (('map', first), ('query', second)):
        folder = tmp_path / name
        folder.mkdir()
        for i, rgb in enumerate(frames):
            cv2.imwrite(str(folder / f'{i:04d}.png'), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        out.append(folder)
    return out


def test_map_stores_statistics_and_eval_writes_a_calibrated_threshold(tmp_path, capsys):
    map_dir, query_dir = _folders(tmp_path)
    map_path = tmp_path / 'map.pt'
    assert map_cli.main(TINY + ['--map-source', str(map_dir), '--out', str(map_path),
                                '--normalisation', 'center']) == 0
    assert stored_statistics(MapDatabase.load(map_path)).name == 'center'
    out = tmp_path / 'r.json'
    # the route against itself: every best match is right, so any target is reachable
    assert eval_cli.main(TINY + ['--map-source', str(map_dir), '--query-source', str(map_dir),
                                 '--normalisation', 'center', '--sequence-length', '4',
                                 '--tolerance-frames', '1', '--json', str(out),
                                 '--target-precision', '0.99',
                                 '--write-threshold', str(map_path)]) == 0
    printed = capsys.readouterr().out
    assert 'recall at 100 % precision' in printed and 'wrote the threshold into' in printed
    results = json.loads(out.read_text())
    block = results['precision']
    assert block['score'] == 'ratio' and len(block['per_query']['score']) == 38
    assert block['operating_point']['precision'] == 1.0
    db = MapDatabase.load(map_path)
    assert db.acceptance['target_precision'] == 0.99
    assert calibrated_ratio(db) == pytest.approx(db.acceptance['threshold'])
    assert results['descriptor']['matching']['sequence_length'] == 4
    # the saved map is evaluated with its statistics and threshold
    assert eval_cli.main(['--map', str(map_path), '--query-source', str(query_dir),
                          '--tolerance-frames', '2', '--json', str(out)]) == 0
    saved = json.loads(out.read_text())
    assert saved['descriptor']['matching']['ratio_in_force'] == pytest.approx(
        db.acceptance['threshold'])


def test_matching_options_are_checked(tmp_path, capsys):
    map_dir, _ = _folders(tmp_path, n=12)
    assert eval_cli.main(TINY + ['--map-source', str(map_dir), '--query-source', str(map_dir),
                                 '--normalisation', 'zscore', '--tolerance-frames', '1']) == 1
    assert 'expected none, center, standardise or whiten' in capsys.readouterr().err
    assert eval_cli.main(TINY + ['--map-source', str(map_dir), '--query-source', str(map_dir),
                                 '--tolerance-frames', '1', '--write-threshold', 'x.pt']) == 1
    assert '--write-threshold needs --target-precision' in capsys.readouterr().err
