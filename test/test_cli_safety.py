"""Saved online maps evaluate, conflicting options are named, outputs are checked first."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import cv2
from node_support import PERIOD, REPO, route, T0, tiny_calibration
import pytest

from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.config import BackboneConfig, Config, NodeConfig, VdnaConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.pipeline.live import LivePipeline

N = 24


def _folder(path: Path, frames) -> Path:
    path.mkdir()
    for i, frame in enumerate(frames):
        cv2.imwrite(str(path / f'{i:03d}.png'), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    return path


def _tiny_cfg(calibration: Path, **node) -> Config:
    return Config(backbone=BackboneConfig(kind='tiny-random'),
                  vdna=VdnaConfig(bins=24, seq_len=3, calibration=str(calibration)),
                  node=NodeConfig(**node))


@pytest.fixture
def online_map(tmp_path) -> tuple[Path, Path]:
    """Save a map with the node's own pipeline in online mode; return it and its frames."""
    frames = route(N, seed=5)
    calib = tiny_calibration(tmp_path / 'calib.pt', frames[:8])
    pipe = LivePipeline(_tiny_cfg(calib, online=True, exclude_recent_s=0.0))
    for i, frame in enumerate(frames):
        pipe.process(frame, T0 + i * PERIOD)
    path = tmp_path / 'online.pt'
    assert pipe.save_map(path) == N - 2
    return path, _folder(tmp_path / 'frames', frames)


def test_eval_of_a_map_saved_online(online_map, tmp_path, capsys):
    path, frames = online_map
    assert (MapDatabase.load(path).frame_indices == -1).all()
    out = tmp_path / 'results.json'
    code = eval_cli.main(['--map', str(path), '--query-source', str(frames),
                          '--tolerance-frames', '1', '--json', str(out)])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert f'{N - 2} of {N - 2} map entries carry no frame index' in printed.out
    results = json.loads(out.read_text())
    # the queries are the very frames the map was built from: each finds its own window
    assert results['recall']['all_queries']['1'] == 1.0
    assert results['counts']['map_entries'] == N - 2


def test_eval_names_options_that_conflict_with_the_map(online_map, capsys):
    path, frames = online_map
    base = ['--map', str(path), '--query-source', str(frames), '--tolerance-frames', '1']
    assert eval_cli.main(base + ['--bins', '16', '--backbone', 'onnx:other.onnx']) == 1
    err = capsys.readouterr().err
    assert "--backbone 'onnx' (map: 'tiny-random')" in err
    assert "--backbone 'other.onnx' (map: '')" in err and '--bins 16 (map: 24)' in err
    assert eval_cli.main(base + ['--calibration', 'c.pt']) == 1
    assert 'carries its own calibration' in capsys.readouterr().err
    # runtime settings apply; --seq-len sets the queries' L (the map's windows stay L=3)
    assert eval_cli.main(base + ['--threads', '1', '--bins', '24', '--seq-len', '5']) == 0
    assert 'Recall@1' in capsys.readouterr().out


def test_node_pipeline_merges_a_partial_backbone_override(online_map):
    path, _ = online_map
    cfg = Config(backbone=BackboneConfig(threads=1), node=NodeConfig(map_path=str(path)))
    pipe = LivePipeline(cfg)
    assert pipe.cfg.backbone.kind == 'tiny-random' and pipe.cfg.backbone.threads == 1
    assert pipe.cfg.vdna.seq_len == 3
    bad = dataclasses.replace(cfg, vdna=VdnaConfig(bins=16))
    with pytest.raises(ConfigError, match=r'vdna.bins 16 \(map: 24\)'):
        LivePipeline(bad)


def test_unwritable_outputs_fail_before_any_work(tmp_path, capsys):
    missing = str(tmp_path / 'no_such_source')
    # the source does not exist either: the output check comes first, so it is what fails
    assert map_cli.main(['--backbone', 'tiny-random', '--map-source', missing,
                         '--out', str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert 'ERROR: --out' in err and 'is a folder; expected a file name' in err
    assert len(err.strip().splitlines()) == 1
    blocker = tmp_path / 'file.txt'
    blocker.write_text('x')
    assert eval_cli.main(['--map-source', missing, '--query-source', missing,
                          '--tolerance-frames', '1', '--json', str(blocker / 'r.json')]) == 1
    assert 'ERROR: cannot write --json' in capsys.readouterr().err
    assert eval_cli.main(['--map-source', missing, '--query-source', missing,
                          '--tolerance-frames', '1', '--plots', str(blocker)]) == 1
    assert 'is a file; expected a folder' in capsys.readouterr().err


@pytest.mark.parametrize('sig, delay', [(signal.SIGINT, 1.0), (signal.SIGTERM, 2.0)])
def test_tools_end_cleanly_on_signals(tmp_path, sig, delay):
    exe = REPO / 'install' / 'vdna_pr_ros' / 'lib' / 'vdna_pr_ros' / 'vdna-pr-map'
    assert exe.exists(), 'run scripts/setup.sh (colcon build) first'
    site = next((exe.parents[1]).glob('python3*/site-packages'))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(site)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]),
        PATH=os.pathsep.join([str(Path(sys.executable).parent), os.environ['PATH']]))
    frames = _folder(tmp_path / 'frames', route(600, seed=1, width=320, height=240))
    proc = subprocess.Popen([str(exe), '--backbone', 'tiny-random', '--map-source', str(frames),
                             '--out', str(tmp_path / 'map.pt')], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(delay)
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, out
    assert 'Traceback' not in out and 'interrupted' in out.strip().splitlines()[-1], out
    assert not (tmp_path / 'map.pt').exists()
    assert not list(tmp_path.glob('.map.pt.*.tmp'))
