"""Image folders: frame period / rate, stamps from a CSV or file names, poses by name or index."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.cli import calibrate as calibrate_cli
from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.errors import ConfigError, SourceError
from vdna_pr_ros.evaluation.evaluate import GroundTruthSpec
from vdna_pr_ros.features.frames import FrameEncoder
from vdna_pr_ros.io import open_source, write_image_bag
from vdna_pr_ros.pipeline.traverse import SourceSpec, traverse_features
from vdna_pr_ros.vdna.calibration import calibrate

N = 10
T0_S = 1_600_000_000.0


def frames(n: int = N, seed: int = 0) -> list[np.ndarray]:
    """Distinct small frames of a panning camera."""
    rng = np.random.default_rng(seed)
    strip = cv2.resize(rng.integers(0, 256, (4, n + 4, 3), dtype=np.uint8), (8 * (n + 4), 32),
                       interpolation=cv2.INTER_CUBIC)
    return [np.ascontiguousarray(strip[:, 8 * i:8 * i + 32]) for i in range(n)]


def folder(path: Path, names: list[str], seed: int = 0) -> Path:
    path.mkdir(parents=True)
    for name, rgb in zip(names, frames(len(names), seed)):
        cv2.imwrite(str(path / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def write_csv(path: Path, header: str, rows: list[tuple]) -> Path:
    path.write_text(header + '\n' + ''.join(','.join(map(str, r)) + '\n' for r in rows))
    return path


NAMES = [f'img_{i:02d}.png' for i in range(N)]


@pytest.fixture(scope='module')
def encoder():
    backbone = build_backbone('tiny-random')
    return FrameEncoder(backbone, calibrate(backbone, [frames(6, seed=9)], bins=16,
                                            source='test'))


def positives(spec_map: SourceSpec, spec_query: SourceSpec, encoder, radius: float):
    feats = [traverse_features(s, encoder, progress=False) for s in (spec_map, spec_query)]
    return GroundTruthSpec(radius_m=radius).frame_gt(*feats).as_lists()


def test_pose_csv_by_name_gives_the_right_positives(tmp_path, encoder):
    """No stamps at all: poses matched by file name (the map walks 1 m per image)."""
    maps = folder(tmp_path / 'map', NAMES)
    queries = folder(tmp_path / 'query', NAMES, seed=1)
    # rows out of order on purpose: matching is by name, not by row
    map_csv = write_csv(tmp_path / 'map.csv', 'name,x,y',
                        [(n, float(i), 0.0) for i, n in reversed(list(enumerate(NAMES)))])
    # the query walks the route backwards, 0.2 m beside it
    query_csv = write_csv(tmp_path / 'query.csv', 'name,x,y',
                          [(n, float(N - 1 - i), 0.2) for i, n in enumerate(NAMES)])
    got = positives(SourceSpec(str(maps), poses=str(map_csv)),
                    SourceSpec(str(queries), poses=str(query_csv)), encoder, 0.5)
    assert [list(p) for p in got] == [[N - 1 - i] for i in range(N)]


def test_pose_csv_by_index_and_every_metres(tmp_path):
    maps = folder(tmp_path / 'map', NAMES)
    csv = write_csv(tmp_path / 'poses.csv', 'index,x,y', [(i, 0.5 * i, 0.0) for i in range(N)])
    kept = [f.name for f in open_source(maps, poses=csv, every_metres=1.0)]
    assert kept == NAMES[::2]
    bad = write_csv(tmp_path / 'bad.csv', 'index,x,y', [(N, 0.0, 0.0)])
    with pytest.raises(SourceError, match=f'names image index {N}, but .* has {N} images'):
        open_source(maps, poses=bad)


def test_stamped_pose_csv_needs_stamped_images(tmp_path, encoder):
    maps = folder(tmp_path / 'map', NAMES)
    csv = write_csv(tmp_path / 'poses.csv', 'stamp,x,y',
                    [(T0_S + 0.25 * i, float(i), 0.0) for i in range(N)])
    # Without a period every image had stamp 0 and so the first pose: now an error.
    with pytest.raises(ConfigError, match='has no stamps .* same pose.*period or rate'):
        open_source(maps, poses=csv)
    stamps = write_csv(tmp_path / 'stamps.csv', 'name,stamp',
                       [(n, T0_S + 0.25 * i) for i, n in enumerate(NAMES)])
    spec = SourceSpec(str(maps), poses=str(csv), stamps=str(stamps))
    feats = traverse_features(spec, encoder, progress=False)
    np.testing.assert_allclose(feats.poses[:, 0], np.arange(N))
    assert feats.stamps_ns[3] == int(round((T0_S + 0.75) * 1e9))
    # a period alone gives stamps 0, 0.25, ...: the CSV's stamps then match none of them
    with pytest.raises(ConfigError, match='no frame of .* matches a pose .* by stamp'):
        traverse_features(SourceSpec(str(maps), poses=str(csv), period_s=0.25), encoder,
                          progress=False)


def test_stamps_from_file_names_and_period(tmp_path):
    names = [f'{T0_S + 0.5 * i:.6f}.png' for i in range(N)]
    maps = folder(tmp_path / 'named', names)
    src = open_source(maps, stamps='names', start_s=1.0, stop_s=2.0)
    got = list(src)
    assert [f.name for f in got] == names[2:5]
    assert got[0].stamp_ns == int(round((T0_S + 1.0) * 1e9))
    nanos = folder(tmp_path / 'nanos', [f'{1_600_000_000_000_000_000 + i * 10**8}.jpg'
                                        for i in range(3)])
    assert [f.stamp_ns for f in open_source(nanos, stamps='names')] == [
        1_600_000_000_000_000_000 + i * 10**8 for i in range(3)]
    assert [f.stamp_ns for f in open_source(maps, period_s=0.5)][:3] == [0, 500_000_000,
                                                                         10**9]
    with pytest.raises(SourceError, match='stamps must increase'):
        stamps = write_csv(tmp_path / 'back.csv', 'index,stamp_ns', [(i, 5 - i) for i in range(N)])
        open_source(maps, stamps=stamps)
    with pytest.raises(SourceError, match='no stamp for 9 of the 10 images'):
        open_source(maps, stamps=write_csv(tmp_path / 'few.csv', 'index,stamp', [(0, 1.0)]))


def test_eval_on_folders_with_rate_and_radius(tmp_path, capsys):
    maps = folder(tmp_path / 'map', NAMES)
    queries = folder(tmp_path / 'query', NAMES, seed=1)
    rows = [(0.25 * i, float(i), 0.0) for i in range(N)]
    map_csv = write_csv(tmp_path / 'map.csv', 'stamp,x,y', rows)
    query_csv = write_csv(tmp_path / 'query.csv', 'stamp,x,y',
                          [(s, x, 0.3) for s, x, _ in rows])
    out = tmp_path / 'r.json'
    argv = ['--backbone', 'tiny-random', '--bins', '16', '--seq-len', '3',
            '--min-calibration-frames', '5', '--map-source', str(maps), '--map-rate', '4',
            '--map-poses', str(map_csv), '--query-source', str(queries), '--query-period',
            '0.25', '--query-poses', str(query_csv), '--radius-m', '0.5', '--json', str(out)]
    assert eval_cli.main(argv) == 0, capsys.readouterr().err
    counts = json.loads(out.read_text())['counts']
    assert counts['queries'] == N - 2 and counts['queries_with_positive'] == N - 2


def test_too_few_frames_for_a_window_fail_before_the_backbone(tmp_path, capsys):
    bag = tmp_path / 'one'
    write_image_bag(bag, [(10**18, frames(1)[0])])
    # a backbone that cannot load: the window check must come first
    argv = ['--backbone', 'onnx:/nonexistent/model.onnx', '--map-source', str(bag),
            '--out', str(tmp_path / 'map.pt')]
    assert map_cli.main(argv) == 1
    err = capsys.readouterr().err
    assert err.strip().count('\n') == 0, err
    assert 'has 1 frame(s) after selection, fewer than one window of L=5' in err
    assert 'nonexistent' not in err


def test_one_image_calibration(tmp_path, capsys, caplog):
    one = folder(tmp_path / 'one', ['a.png'])
    argv = ['--backbone', 'tiny-random', '--bins', '16', '--images-source', str(one),
            '--out', str(tmp_path / 'c.pt')]
    assert calibrate_cli.main(argv) == 1
    err = capsys.readouterr().err
    assert 'would use 1 image(s), fewer than the minimum of 5' in err
    assert '--min-calibration-frames 1' in err and not (tmp_path / 'c.pt').exists()
    with caplog.at_level(logging.WARNING):
        assert calibrate_cli.main(argv + ['--min-calibration-frames', '1']) == 0
    assert 'calibrating on only 1 image(s)' in caplog.text
    assert (tmp_path / 'c.pt').is_file()
