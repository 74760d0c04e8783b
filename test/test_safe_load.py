"""A crafted pickle in any file the package reads never runs and is refused in one line."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vdna_pr_ros.backbones.dinov2 import load_official
from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.encoder.checkpoint import EncoderCheckpoint
from vdna_pr_ros.errors import VdnaPrError
from vdna_pr_ros.evaluation import gt_from_vprbench_npy
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.safe_load import load_error_text, load_npy, one_line, RefusedPickle
from vdna_pr_ros.vdna.calibration import Calibration


class _Payload:
    """Unpickling this calls ``open(marker, 'w')``: the marker file shows that code ran."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, 'w')


def _evil_torch(path: Path, marker: Path) -> Path:
    torch.save({'meta': {'kind': 'map', 'format_version': 1, 'x': _Payload(marker)},
                'tensors': {'t': torch.zeros(2)}}, path)
    return path


def _evil_npy(path: Path, marker: Path) -> Path:
    rows = np.empty((2, 2), dtype=object)
    rows[0] = 0, [0]
    rows[1] = 1, _Payload(marker)
    np.save(path, rows, allow_pickle=True)
    return path


def _one_refusal_line(text: str, path: Path) -> None:
    assert '\n' not in text.strip() and '\x1b' not in text, text
    assert str(path) in text and 'refused' in text, text
    assert 'open) that loading would execute' in text, text


@pytest.mark.parametrize('load', [MapDatabase.load, Calibration.load, EncoderCheckpoint.load,
                                  lambda path: load_official(path, 'vitb14')],
                         ids=['map', 'calibration', 'checkpoint', 'dinov2-pth'])
def test_crafted_torch_files_never_run(tmp_path, load):
    marker = tmp_path / 'marker'
    path = _evil_torch(tmp_path / 'evil.pt', marker)
    with pytest.raises(VdnaPrError) as info:
        load(path)
    assert not marker.exists()
    _one_refusal_line(str(info.value), path)


def test_crafted_gt_npy_never_runs(tmp_path):
    marker = tmp_path / 'marker'
    path = _evil_npy(tmp_path / 'ground_truth_new.npy', marker)
    with pytest.raises(VdnaPrError) as info:
        gt_from_vprbench_npy(path)
    assert not marker.exists()
    _one_refusal_line(str(info.value), path)
    assert 'numpy arrays, lists and numbers' in str(info.value)


def test_eval_refuses_crafted_gt_npy_before_any_work(tmp_path, capsys):
    marker = tmp_path / 'marker'
    path = _evil_npy(tmp_path / 'gt.npy', marker)
    for side in ('map', 'query'):
        (tmp_path / side).mkdir()
        for i in range(4):
            cv2.imwrite(str(tmp_path / side / f'{i}.png'), np.full((8, 8, 3), i, np.uint8))
    code = eval_cli.main(['--map-source', str(tmp_path / 'map'), '--query-source',
                          str(tmp_path / 'query'), '--gt-npy', str(path)])
    err = capsys.readouterr().err
    assert code == 1 and not marker.exists()
    _one_refusal_line(err, path)


def test_numpy_object_arrays_still_load(tmp_path):
    """Nested arrays, numpy scalars, lists, strings and plain arrays: no names beyond numpy."""
    rows = np.empty((3, 2), dtype=object)
    rows[0] = np.int64(2), np.array([0, 1], np.int32)
    rows[1] = 0, [3.0, 4.0]
    rows[2] = 1, ('a', None)
    np.save(tmp_path / 'o.npy', rows, allow_pickle=True)
    back = load_npy(tmp_path / 'o.npy')
    assert back.shape == (3, 2) and back[0, 0] == 2 and back[0, 1].tolist() == [0, 1]
    assert back[1, 1] == [3.0, 4.0] and back[2, 1] == ('a', None)
    np.save(tmp_path / 'f.npy', np.arange(6.0).reshape(2, 3))
    assert load_npy(tmp_path / 'f.npy').tolist() == [[0, 1, 2], [3, 4, 5]]


def test_refusal_text_is_one_line_without_colours():
    torch_like = __import__('pickle').UnpicklingError(
        'Weights only load failed. \x1b[1mIn PyTorch 2.6\x1b[0m ...\n\n'
        'Trying to load unsupported GLOBAL posix.system whose module posix is blocked.\n')
    text = load_error_text(torch_like)
    assert text == str(RefusedPickle('posix.system')) and '\n' not in text
    assert one_line('a\x1b[31m b\n\n c') == 'a b c'
