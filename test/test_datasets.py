"""Tests of the dataset adapters on tiny fixtures in each real layout, and on ../shared."""

from __future__ import annotations

from pathlib import Path

from conftest import require_shared
import cv2
import numpy as np
import pytest

from vdna_pr_ros.datasets import (
    list_images, load_gardens_point, load_msls, load_nordland, load_robotcar,
    load_utm_folders, load_vg_benchmark, load_vprbench, parse_utm_filename, PlaceDataset)
from vdna_pr_ros.errors import DatasetError, SourceError
from vdna_pr_ros.evaluation import GroundTruth


def _image(path: Path, value: int = 128) -> Path:
    """Write a tiny real image (format from the suffix)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((4, 6, 3), value, dtype=np.uint8))
    return path


def _lists(gt: GroundTruth) -> list[list[int]]:
    """Return the ground truth as plain lists."""
    return [a.tolist() for a in gt.as_lists()]


# ---------------------------------------------------------------- helpers


def test_list_images_natural_order_and_errors(tmp_path):
    """Images are listed in natural order; bad folders raise."""
    for name in ('10.jpg', '9.jpg', '100.png'):
        _image(tmp_path / name)
    (tmp_path / 'notes.txt').write_text('not an image')
    assert [p.name for p in list_images(tmp_path)] == ['9.jpg', '10.jpg', '100.png']
    with pytest.raises(SourceError, match=r'does not exist or is not a folder'):
        list_images(tmp_path / 'missing')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(DatasetError, match=r'holds no images'):
        list_images(tmp_path / 'empty')


def test_place_dataset_checks_lengths(tmp_path):
    """Ground truth and per-image arrays must match the image lists."""
    gt = GroundTruth.from_lists([[0], [1]], num_map=2)
    paths = [tmp_path / 'a.png', tmp_path / 'b.png']
    with pytest.raises(DatasetError, match=r'has 2 query rows but the dataset \'x\' has 1'):
        PlaceDataset('x', paths, paths[:1], gt)
    with pytest.raises(DatasetError, match=r'x map_positions has shape \(2,\), expected '
                                           r'\(2, 2\)'):
        PlaceDataset('x', paths, paths, gt, map_positions=np.zeros(2))


# ---------------------------------------------------------------- Gardens Point / Nordland


def test_gardens_point_fixture(tmp_path):
    """Gardens Point: same index, +-2 frames, window ground truth."""
    for walk in ('day_left', 'day_right'):
        for i in range(6):
            _image(tmp_path / walk / f'Image{i:03d}.jpg', 20 * i)
    ds = load_gardens_point(tmp_path)
    assert ds.map_images[0] == tmp_path / 'day_right' / 'Image000.jpg'
    assert ds.query_images[5] == tmp_path / 'day_left' / 'Image005.jpg'
    assert _lists(ds.ground_truth)[0] == [0, 1, 2] and _lists(ds.ground_truth)[3] == [
        1, 2, 3, 4, 5]
    # Windows of 3 frames with a map keyframe step of 2: ids are the windows' last frames.
    win = ds.ground_truth_for(np.array([2, 5]), np.array([2, 4]))
    assert _lists(win) == [[0, 1], [1]]
    _image(tmp_path / 'day_left' / 'Image006.jpg')
    with pytest.raises(DatasetError, match=r'has 6 images but .* has 7'):
        load_gardens_point(tmp_path)


def test_nordland_fixture(tmp_path):
    """Nordland: names in both seasons, frame range, errors."""
    for frame in (10, 20, 30, 40, 50):
        _image(tmp_path / 'summer' / f'images-{frame:05d}.png')
        if frame != 30:
            _image(tmp_path / 'winter' / f'images-{frame:05d}.png')
    ds = load_nordland(tmp_path, tolerance=0)
    assert [p.name for p in ds.query_images] == [
        'images-00010.png', 'images-00020.png', 'images-00040.png', 'images-00050.png']
    assert [p.parent.name for p in ds.map_images] == ['summer'] * 4
    assert _lists(ds.ground_truth) == [[0], [1], [2], [3]]
    part = load_nordland(tmp_path, tolerance=1, frame_range=(0, 40))
    assert len(part.map_images) == 3
    assert _lists(part.ground_truth) == [[0, 1], [0, 1, 2], [1, 2]]
    with pytest.raises(DatasetError, match=r'no image name is present in both .* within '
                                           r'frames \(100, 200\)'):
        load_nordland(tmp_path, frame_range=(100, 200))
    with pytest.raises(SourceError, match=r"autumn' does not exist"):
        load_nordland(tmp_path, query_season='autumn')


def test_real_gardens_point():
    """The real Gardens Point walks in ../shared."""
    root = require_shared('data', 'gardens_point')
    ds = load_gardens_point(root)
    assert len(ds.map_images) == len(ds.query_images) == 200
    assert ds.map_images[17].name == ds.query_images[17].name == 'Image017.jpg'
    assert ds.map_images[0].parent.name == 'day_right'
    assert ds.ground_truth.counts[[0, 1, 100, 199]].tolist() == [3, 4, 5, 3]
    assert ds.eval_tolerance == 2 and ds.ground_truth.num_without_positive == 0


def test_real_nordland():
    """The real Nordland seasons in ../shared and the training split."""
    root = require_shared('data', 'nordland_64x32')
    ds = load_nordland(root)
    assert len(ds.map_images) == len(ds.query_images) == 2384
    assert ds.map_images[-1].name == 'images-23840.png'
    assert ds.query_images[5].parent.name == 'winter'
    train = load_nordland(root, frame_range=(0, 19040))
    assert len(train.map_images) == 1904 and train.map_images[-1].name == 'images-19040.png'
    assert train.ground_truth[100].tolist() == [99, 100, 101]


# ---------------------------------------------------------------- MSLS


def _write_csv(path: Path, header: str, rows: list[str]) -> None:
    """Write a CSV file with a header line."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('\n'.join([header] + rows) + '\n')


def _msls_side(folder: Path, entries: list[tuple]) -> None:
    """Write one MSLS side: entries of (key, easting, northing, pano, seq, frame)."""
    post, raw, seq = [], [], []
    for i, (key, east, north, pano, seq_key, frame) in enumerate(entries):
        _image(folder / 'images' / f'{key}.jpg')
        post.append(f'{i},{key},{east},{north},False,False,Forward,0')
        raw.append(f'{i},{key},5.1,52.3,90.0,1500000000000,{pano}')
        seq.append(f'{i},{key},{frame},{seq_key}')
    _write_csv(folder / 'postprocessed.csv',
               ',key,easting,northing,night,control_panel,view_direction,unique_cluster', post)
    _write_csv(folder / 'raw.csv', ',key,lon,lat,ca,captured_at,pano', raw)
    _write_csv(folder / 'seq_info.csv', ',key,frame_number,sequence_key', seq)


def _msls_fixture(root: Path) -> None:
    for city in ('amman', 'boston'):
        base = root / 'train_val' / city
        _msls_side(base / 'database', [
            (f'{city}_db2', 100.0, 0.0, 'False', 's1', 2),
            (f'{city}_db0', 0.0, 0.0, 'False', 's1', 0),
            (f'{city}_pano', 0.0, 1.0, 'True', 's1', 1),
            (f'{city}_db9', 500.0, 0.0, 'False', 's0', 0)])
        _msls_side(base / 'query', [
            (f'{city}_q0', 5.0, 0.0, 'False', 'sq', 0),
            (f'{city}_q1', 300.0, 0.0, 'False', 'sq', 1)])


def test_msls_fixture(tmp_path):
    """MSLS: sequence order, panoramas dropped, positives within a city."""
    _msls_fixture(tmp_path)
    ds = load_msls(tmp_path, cities='amman,boston')
    # Sorted by (sequence, frame); the panorama is dropped.
    assert [p.stem for p in ds.map_images] == [
        'amman_db9', 'amman_db0', 'amman_db2', 'boston_db9', 'boston_db0', 'boston_db2']
    assert ds.map_images[0] == tmp_path / 'train_val/amman/database/images/amman_db9.jpg'
    assert ds.map_positions[1].tolist() == [0.0, 0.0]
    assert ds.map_sequences.tolist()[:3] == ['amman/s0', 'amman/s1', 'amman/s1']
    # Both cities share UTM coordinates; positives stay within a city.
    assert _lists(ds.ground_truth) == [[1], [], [4], []]
    assert ds.ground_truth.num_without_positive == 2 and ds.eval_radius_m == 25.0
    assert _lists(ds.positives(radius_m=210.0)) == [[1, 2], [0, 2], [4, 5], [3, 5]]
    one = load_msls(tmp_path, cities=['boston'], exclude_panos=False)
    assert len(one.map_images) == 4 and one.name == 'msls:boston'


def test_msls_errors(tmp_path):
    """MSLS: unknown cities, missing folders, images and columns."""
    _msls_fixture(tmp_path)
    with pytest.raises(DatasetError, match=r"cities \['paris'\] not found .* present: "
                                           r"\['amman', 'boston'\]"):
        load_msls(tmp_path, cities=['paris'])
    with pytest.raises(SourceError, match=r'expected <root>/train_val/<city>'):
        load_msls(tmp_path / 'nowhere')
    (tmp_path / 'train_val/amman/query/images/amman_q1.jpg').unlink()
    with pytest.raises(DatasetError, match=r'1 of 2 images listed in .* are missing'):
        load_msls(tmp_path, cities='amman')
    _write_csv(tmp_path / 'train_val/boston/query/postprocessed.csv', ',key,lat,lon',
               ['0,boston_q0,1,2'])
    with pytest.raises(DatasetError, match=r"lacks the column\(s\) \['easting', 'northing'\]"):
        load_msls(tmp_path, cities='boston')


# ---------------------------------------------------------------- @utm@ file names


def _utm_name(east: float, north: float, tag: str) -> str:
    """Return a Pitts30k-style file name."""
    return f'@{east:.2f}@{north:.2f}@17@T@40.44@-80.00@{tag}@@@@@@pitch1_yaw1@.jpg'


def test_utm_filenames_fixture(tmp_path):
    """The @easting@northing@ layout (Pitts30k / St Lucia)."""
    base = tmp_path / 'pitts30k' / 'images' / 'test'
    for i, east in enumerate((585000.0, 585010.0, 585100.0)):
        _image(base / 'database' / _utm_name(east, 4477000.0, f'd{i}'))
    _image(base / 'queries' / _utm_name(585004.0, 4477003.0, 'q0'))
    _image(base / 'queries' / 'sub' / _utm_name(585500.0, 4477000.0, 'q1'))
    ds = load_vg_benchmark(tmp_path / 'pitts30k')
    assert ds.name == 'pitts30k:test' and len(ds.query_images) == 2
    assert ds.map_positions[:, 0].tolist() == [585000.0, 585010.0, 585100.0]
    assert ds.query_positions.tolist() == [[585004.0, 4477003.0], [585500.0, 4477000.0]]
    assert _lists(ds.ground_truth) == [[0, 1], []]
    assert parse_utm_filename('@1.5@2.5@x.png') == (1.5, 2.5)
    _image(base / 'queries' / 'plain.jpg')
    with pytest.raises(DatasetError, match=r"'plain.jpg' does not follow the "
                                           r'@easting@northing@... naming'):
        load_utm_folders(base / 'database', base / 'queries')


# ---------------------------------------------------------------- VPR-Bench


def test_vprbench_fixture(tmp_path):
    """VPR-Bench folders with numeric names and window restriction."""
    for i in range(11):
        _image(tmp_path / 'ref' / f'{i}.jpg', 10 * i)
    for i in range(3):
        _image(tmp_path / 'query' / f'{i}.jpg')
    rows = np.empty((3, 2), dtype=object)
    rows[0], rows[1], rows[2] = [0, [9, 10]], [1, np.array([2])], [2, [10]]
    np.save(tmp_path / 'ground_truth_new.npy', rows, allow_pickle=True)
    ds = load_vprbench(tmp_path)
    assert [p.name for p in ds.map_images][8:] == ['8.jpg', '9.jpg', '10.jpg']
    assert _lists(ds.ground_truth) == [[9, 10], [2], [10]] and ds.ground_truth.num_map == 11
    # Windows: map entries whose last frame is 2 or 10; explicit GT is restricted.
    assert _lists(ds.ground_truth_for(np.array([0, 1]), np.array([2, 10]))) == [[1], [0]]
    _image(tmp_path / 'query' / '3.jpg')
    with pytest.raises(DatasetError, match=r'has 3 rows but there are 4 queries'):
        load_vprbench(tmp_path)


# ---------------------------------------------------------------- RobotCar


def _robotcar_run(run: Path, t0: int, image_offsets_s: list[float], east0: float) -> None:
    """Write a RobotCar-style run: INS CSV and timestamp-named images."""
    rows = []
    for k in range(0, 21):  # 10 Hz INS for 2 s, moving 1 m per tick eastwards
        rows.append(f'{t0 + k * 100000},INS_SOLUTION_GOOD,51.7,-1.2,100.0,'
                    f'{5735000.0 + 0.0},{east0 + k},-100.0,30U,0,0,0,0,0,0')
    _write_csv(run / 'gps' / 'ins.csv',
               'timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,'
               'utm_zone,velocity_north,velocity_east,velocity_down,roll,pitch,yaw', rows)
    for off in image_offsets_s:
        _image(run / 'stereo' / 'centre' / f'{t0 + int(off * 1e6)}.png')


def test_robotcar_fixture(tmp_path):
    """RobotCar: nearest INS pose, dropped images, errors."""
    t0 = 1418132416737115
    _robotcar_run(tmp_path / 'map_run', t0, [0.0, 0.52, 1.0, 9.0], 620000.0)
    _robotcar_run(tmp_path / 'query_run', t0 + 10**9, [0.04, 1.96], 620000.0)
    ds = load_robotcar(tmp_path / 'map_run', tmp_path / 'query_run', radius_m=3.0)
    # Image at +9 s is 7 s from the last pose: dropped. +0.52 s takes the +0.5 s pose.
    assert len(ds.map_images) == 3
    assert ds.map_positions[:, 0].tolist() == [620000.0, 620005.0, 620010.0]
    assert ds.map_positions[0, 1] == 5735000.0
    assert ds.query_positions[:, 0].tolist() == [620000.0, 620020.0]
    assert ds.map_timestamps[1] == pytest.approx((t0 + 520000) / 1e6)
    assert _lists(ds.ground_truth) == [[0], []]
    with pytest.raises(DatasetError, match=r'no image lies within 0.001 s of a pose'):
        load_robotcar(tmp_path / 'map_run', tmp_path / 'query_run', max_gap_s=0.001)
    _image(tmp_path / 'map_run' / 'stereo' / 'centre' / 'left.png')
    with pytest.raises(DatasetError, match=r'named <microsecond timestamp>.png'):
        load_robotcar(tmp_path / 'map_run', tmp_path / 'query_run')
