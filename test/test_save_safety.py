"""Nothing lost, nothing silently wrong: full disks, stale temporaries, checksums, huge images."""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path
import shutil
import subprocess
import sys
import time

from conftest import skip_unless_required
import cv2
import numpy as np
import pytest

from vdna_pr_ros.artefacts import (
    atomic_path, check_output_path, load_artefact, save_artefact, tensors_checksum)
from vdna_pr_ros.errors import ArtefactFormatError, DecodeError, OutputError
from vdna_pr_ros.io import images
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_file import MAP_FORMAT_VERSION
from vdna_pr_ros.pipeline.live_map import LiveMap, MapOverwriteError

DIM, L = 64, 3


def make_map(n: int, seed: int = 0) -> MapDatabase:
    rng = np.random.default_rng(seed)
    db = MapDatabase(DIM, L, {'method': 'test', 'bins': 8})
    desc = rng.random((n, DIM), dtype=np.float32) * 0.02
    db.extend(desc, np.arange(n * L, dtype=np.int64).reshape(n, L), source='unit')
    return db


@contextlib.contextmanager
def small_disk(folder: Path, size: str = '256k', options: str = ''):
    """
    Mount a tmpfs of ``size`` on ``folder`` (a real full disk).

    As root, or through ``sudo -n`` (a CI runner's passwordless sudo); where neither may mount
    the test skips, and fails instead under CI (``conftest.skip_unless_required``).
    """
    folder.mkdir(parents=True, exist_ok=True)
    opts = f'size={size}' + (f',{options}' if options else '')
    prefix: list[str] = []
    if os.geteuid() != 0 and shutil.which('sudo'):  # mounted by root, owned by this user
        prefix = ['sudo', '-n']
        opts += f',uid={os.getuid()},gid={os.getgid()}'
    done = subprocess.run(prefix + ['mount', '-t', 'tmpfs', '-o', opts, 'tmpfs', str(folder)],
                          capture_output=True, text=True)
    if done.returncode:
        skip_unless_required(f'cannot mount a small tmpfs on {folder} '
                             f'({done.stderr.strip()}): needs root or passwordless sudo')
    try:
        yield folder
    finally:
        subprocess.run(prefix + ['umount', '-l', str(folder)], capture_output=True)


def test_full_disk_keeps_previous_file_and_map(tmp_path):
    with small_disk(tmp_path / 'disk') as disk:
        path = disk / 'map.pt'
        small = make_map(20, seed=1)
        small.save(path)
        before = path.read_bytes()
        big = make_map(2000, seed=2)  # ~0.5 MB of descriptors: does not fit
        big_id = big.map_id
        with pytest.raises(OutputError, match=r'cannot write .*map\.pt'):
            big.save(path)
        assert path.read_bytes() == before, 'the previous file must survive'
        assert big.map_id == big_id and len(big) == 2000, 'the map in memory is unchanged'
        assert sorted(p.name for p in disk.iterdir()) == ['map.pt'], 'no temporary left'
        assert len(MapDatabase.load(path)) == 20


def test_stale_temporaries_of_killed_writers_are_removed(tmp_path):
    path = tmp_path / 'map.pt'
    dead = subprocess.run([sys.executable, '-c', 'import os; print(os.getpid())'],
                          capture_output=True, text=True).stdout.strip()
    stale = tmp_path / f'.map.pt.{dead}.abcd1234.tmp'
    legacy = tmp_path / '.map.pt.k3j4h5g6.tmp'
    alive = tmp_path / f'.map.pt.{os.getpid()}.zzzz9999.tmp'  # a writer still running
    for tmp in (stale, legacy, alive):
        tmp.write_bytes(b'partial')
    old = time.time() - 7200
    os.utime(legacy, (old, old))
    make_map(5).save(path)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(['map.pt', alive.name])


def test_output_paths_are_checked_before_work(tmp_path):
    with pytest.raises(OutputError, match='is a folder; expected a file name'):
        check_output_path(tmp_path, '--out')
    blocker = tmp_path / 'file.txt'
    blocker.write_text('x')
    with pytest.raises(OutputError, match=r'cannot write --json .*file\.txt/out\.json'):
        check_output_path(blocker / 'out.json', '--json')
    with pytest.raises(OutputError, match='is a file; expected a folder'):
        check_output_path(blocker, '--plots', folder=True)
    with small_disk(tmp_path / 'ro', options='ro') as ro:
        with pytest.raises(OutputError, match='Read-only file system'):
            check_output_path(ro / 'map.pt', '--out')
    assert check_output_path(tmp_path / 'new' / 'map.pt') == tmp_path / 'new' / 'map.pt'
    assert not list((tmp_path / 'new').iterdir()), 'the probe leaves nothing behind'


def test_atomic_path_wraps_any_writer_failure(tmp_path):
    path = tmp_path / 'out.bin'
    path.write_bytes(b'old')
    with pytest.raises(OutputError, match=r'RuntimeError: \[enforce fail'):
        with atomic_path(path) as tmp:
            tmp.write_bytes(b'new, half')
            raise RuntimeError('[enforce fail at inline_container.cc:672] . unexpected pos')
    assert path.read_bytes() == b'old'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.bin']


def _flip_descriptor_bytes(path: Path, db: MapDatabase) -> None:
    raw = bytearray(path.read_bytes())
    needle = db.descriptors[3].tobytes()
    at = raw.find(needle)
    assert at >= 0, 'the descriptors are stored uncompressed'
    raw[at + 1] ^= 0x44  # one float of entry 3 becomes ~1e3 times larger
    raw[at + 2] ^= 0x10
    path.write_bytes(bytes(raw))


def test_flipped_bytes_in_a_map_are_refused(tmp_path):
    path = tmp_path / 'map.pt'
    db = make_map(30)
    db.save(path)
    _flip_descriptor_bytes(path, db)
    with pytest.raises(ArtefactFormatError, match=r"map\.pt' is damaged: its arrays do not "
                       'match the checksum'):
        MapDatabase.load(path)


def test_non_finite_descriptors_are_refused(tmp_path):
    path = tmp_path / 'map.pt'
    db = make_map(10)
    db._desc.view[4, 7] = np.inf  # a writer that stored garbage, checksum and all
    db.save(path)
    with pytest.raises(ArtefactFormatError, match=r'1 descriptor\(s\) hold NaN or inf '
                       r'\(first: entry 4\)'):
        MapDatabase.load(path)


def test_version_1_maps_still_load_unverified(tmp_path, caplog):
    path = tmp_path / 'old.pt'
    db = make_map(8)
    meta, tensors = db._payload()
    del meta['parent_id']
    save_artefact(path, 'map', 1, meta, tensors)
    with caplog.at_level(logging.INFO):
        old = MapDatabase.load(path)
    assert len(old) == 8 and old.map_id == db.map_id
    assert 'carries no checksum' in caplog.text
    old.save(tmp_path / 'new.pt')
    meta, tensors = load_artefact(tmp_path / 'new.pt', 'map', MAP_FORMAT_VERSION)
    assert meta['checksum'] == tensors_checksum(tensors)
    assert meta['format_version'] == MAP_FORMAT_VERSION == 3


def test_every_save_gets_a_new_id(tmp_path):
    db = make_map(4)
    first = db.map_id
    db.save(tmp_path / 'a.pt')
    db.save(tmp_path / 'b.pt')
    a, b = MapDatabase.load(tmp_path / 'a.pt'), MapDatabase.load(tmp_path / 'b.pt')
    assert len({first, a.map_id, b.map_id}) == 3
    assert (a.parent_id, b.parent_id) == (first, a.map_id)


def test_live_map_refuses_to_overwrite_another_map(tmp_path):
    path = tmp_path / 'session.pt'
    make_map(52, seed=1).save(path)
    before = path.read_bytes()
    restarted = LiveMap(make_map(44, seed=2), {})
    with pytest.raises(MapOverwriteError, match=r'holds another map \(id .*not overwritten: '
                       'set node.overwrite_map:=true'):
        restarted.save(path)
    assert path.read_bytes() == before
    restarted.save(path, overwrite=True)
    assert len(MapDatabase.load(path)) == 44
    restarted.save(path)  # its own file now: saving again is fine
    junk = tmp_path / 'notes.pt'
    junk.write_text('my notes')
    with pytest.raises(MapOverwriteError, match='not a readable map'):
        restarted.save(junk)
    assert junk.read_text() == 'my notes'
    loaded = LiveMap.read(path)
    loaded.save(path)  # the map it was loaded from
    assert MapDatabase.load(path).parent_id in loaded.lineage


def test_header_sizes_are_read_without_decoding():
    for shape, flags in (((30, 50), []), ((31, 17, 3), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])):
        img = np.zeros(shape, np.uint8)
        for ext in ('.png', '.jpg'):
            ok, buf = cv2.imencode(ext, img, flags if ext == '.jpg' else [])
            assert images.header_size(buf) == (shape[1], shape[0]), ext
    assert images.header_size(np.frombuffer(b'BM not an image', np.uint8)) is None


HUGE_PROBE = """
import resource, sys
import numpy as np
from vdna_pr_ros.errors import DecodeError
from vdna_pr_ros.io import images
raw = open(sys.argv[1], 'rb').read()
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
for decode in (lambda: images.read_image_file(sys.argv[1]),
               lambda: images.decode_compressed('png', raw)):
    try:
        decode()
        print('DECODED')
    except DecodeError as err:
        print(err.reason, err)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print('GROWTH_KB', after - before)
"""


def test_huge_png_refused_before_decoding(tmp_path):
    ok, buf = cv2.imencode('.png', np.zeros((15000, 15000), np.uint8))
    path = tmp_path / 'bomb.png'
    path.write_bytes(buf.tobytes())
    assert path.stat().st_size < 1_000_000
    done = subprocess.run([sys.executable, '-c', HUGE_PROBE, str(path)], capture_output=True,
                          text=True, timeout=120)
    lines = done.stdout.splitlines()
    assert done.returncode == 0, done.stderr
    assert len(lines) == 3 and all(line.startswith('huge ') for line in lines[:2]), lines
    assert '15000x15000 (225000000 pixels) is above the limit of 50000000' in lines[0]
    growth_mb = int(lines[2].split()[1]) / 1024
    assert growth_mb < 100, f'RSS grew {growth_mb:.0f} MB'
    with pytest.raises(DecodeError, match='huge image 15000x15000'):
        images.decode_compressed('png', buf, max_pixels=1000)
