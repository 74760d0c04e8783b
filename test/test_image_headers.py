"""A JPEG or PNG whose header lies about its size is refused before the picture is allocated."""

from __future__ import annotations

import subprocess
import sys
import zlib

from conftest import require_shared
import cv2
import numpy as np
import pytest

from vdna_pr_ros.errors import DecodeError
from vdna_pr_ros.io import images
from vdna_pr_ros.io.headers import declared_size


def _jpeg_claiming(raw: bytes, width: int, height: int) -> bytes:
    """Rewrite the size in a JPEG's start of frame, leaving its data as it was."""
    data, pos = bytearray(raw), 2
    while data[pos + 1] not in (0xC0, 0xC1, 0xC2):
        pos += 2 + int.from_bytes(data[pos + 2:pos + 4], 'big')
    data[pos + 5:pos + 9] = height.to_bytes(2, 'big') + width.to_bytes(2, 'big')
    return bytes(data)


def _png_claiming(raw: bytes, width: int, height: int) -> bytes:
    """Rewrite a PNG's IHDR size and its CRC, so that the decoder accepts the chunk."""
    data = bytearray(raw)
    data[16:24] = width.to_bytes(4, 'big') + height.to_bytes(4, 'big')
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, 'big')
    return bytes(data)


def _photo_jpeg() -> bytes:
    """Encode a 960x540 JPEG of about 60 kB, like the Gardens Point frames (52 kB)."""
    rng = np.random.default_rng(3)
    img = cv2.resize(rng.integers(0, 255, (27, 48, 3), dtype=np.uint8), (960, 540))
    return images.encode_compressed(img, 'jpeg', quality=80)


RSS_PROBE = """
import resource, sys
import cv2
import numpy as np
from vdna_pr_ros.errors import DecodeError
from vdna_pr_ros.io import images
raw = open(sys.argv[1], 'rb').read()
peak = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
before = peak()
try:
    images.decode_compressed('jpeg', raw)
    print('DECODED')
except DecodeError as err:
    print(err.reason, err)
print('REFUSED_KB', peak() - before)
before = peak()
cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)  # what the check saves
print('DECODER_KB', peak() - before)
"""


def test_lying_jpeg_refused_before_allocation(tmp_path):
    """A ~50 kB JPEG whose SOF says 7000x7000 (49 Mpixel, under MAX_PIXELS) never decodes."""
    lie = _jpeg_claiming(_photo_jpeg(), 7000, 7000)
    assert 7000 * 7000 <= images.MAX_PIXELS and len(lie) < 95_000
    path = tmp_path / 'lie.jpg'
    path.write_bytes(lie)
    done = subprocess.run([sys.executable, '-c', RSS_PROBE, str(path)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith('corrupt ') and 'announces 7000x7000' in lines[0], lines
    refused_mb, decoder_mb = (int(line.split()[1]) / 1024 for line in lines[1:3])
    print(f'peak RSS growth: refused {refused_mb:.1f} MB, decoded by OpenCV {decoder_mb:.0f} MB')
    assert refused_mb < 10, lines
    # OpenCV on the same bytes usually fills 7000x7000x3 (+260-280 MB here); not asserted:
    # on some runs libjpeg gives up on the truncated data before touching the pages.


def test_lying_png_refused():
    """A PNG whose IHDR (with a good CRC) says 7000x7000 but whose IDAT holds 1000 rows."""
    lie = _png_claiming(images.encode_compressed(np.zeros((1000, 7000, 3), np.uint8), 'png'),
                        7000, 7000)
    with pytest.raises(DecodeError, match=r'announces 7000x7000 pixels but the file holds '
                       r'\d+ bytes of image data, fewer than the 142449') as info:
        images.decode_compressed('png', lie)
    assert info.value.reason == 'corrupt'


@pytest.mark.parametrize('ext, flags', [
    ('.png', [cv2.IMWRITE_PNG_COMPRESSION, 9]),
    ('.jpg', [cv2.IMWRITE_JPEG_QUALITY, 0]),
    ('.jpg', [cv2.IMWRITE_JPEG_PROGRESSIVE, 1, cv2.IMWRITE_JPEG_OPTIMIZE, 1,
              cv2.IMWRITE_JPEG_QUALITY, 0]),
    ('.jpg', [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_411]),
])
@pytest.mark.parametrize('channels', [1, 3])
def test_most_compressible_true_images_pass(ext, flags, channels):
    """A flat picture (the smallest file of its size) still holds the bytes its size needs."""
    shape = (3000, 2000, 3) if channels == 3 else (3000, 2000)
    ok, buf = cv2.imencode(ext, np.zeros(shape, np.uint8), flags)
    size = declared_size(buf)
    assert ok and (size.width, size.height) == (2000, 3000) and size.plausible, size
    assert images.decode_compressed('', buf).shape == (3000, 2000, 3)


def test_real_frames_pass():
    """Every Gardens Point and Corridor frame is read as before."""
    data = require_shared('data')
    files = sorted(data.glob('gardens_point/*/*.jpg')) + sorted(data.glob('corridor/*/*.jpg'))
    assert len(files) > 400
    for path in files:
        size = declared_size(np.fromfile(path, np.uint8))
        assert size.plausible, (path, size)
    assert images.read_image_file(files[0]).shape == (540, 960, 3)
