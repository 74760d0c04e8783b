"""
Decode ROS image messages and image files into HxWx3 uint8 RGB arrays, and encode them back.

Functions take plain message fields (no rclpy), so the ROS node and the offline tools share one
decoder. Every failure raises :class:`~vdna_pr_ros.errors.DecodeError` whose message names the
source and whose ``reason`` attribute is a short machine-readable kind (``'encoding'``,
``'size'``, ``'short'``, ``'huge'``, ``'empty'``, ``'corrupt'``, ``'depth'``, ``'missing'``), so
callers that skip bad frames can count them per kind.
"""

from __future__ import annotations

from pathlib import Path
import re
from typing import Any, NamedTuple

import cv2
import numpy as np

from vdna_pr_ros.errors import DecodeError
from vdna_pr_ros.io.headers import declared_size

#: Largest image (width * height) accepted by default; bigger ones are refused as 'huge'.
#: PNG and JPEG sizes are read from their headers (and checked against the bytes that carry
#: them, io/headers.py) and refused before decoding; other containers are checked once decoded.
MAX_PIXELS = 50_000_000


class _Encoding(NamedTuple):
    channels: int
    bytes_per_channel: int
    #: Channel indices that give R, G, B (None for single-channel encodings).
    rgb_order: tuple[int, int, int] | None


# 8UC3/8UC4 carry no colour order; they follow the OpenCV (and cv_bridge) BGR convention.
_ENCODINGS = {
    'rgb8': _Encoding(3, 1, (0, 1, 2)),
    'bgr8': _Encoding(3, 1, (2, 1, 0)),
    'rgba8': _Encoding(4, 1, (0, 1, 2)),
    'bgra8': _Encoding(4, 1, (2, 1, 0)),
    'rgb16': _Encoding(3, 2, (0, 1, 2)),
    'bgr16': _Encoding(3, 2, (2, 1, 0)),
    'rgba16': _Encoding(4, 2, (0, 1, 2)),
    'bgra16': _Encoding(4, 2, (2, 1, 0)),
    'mono8': _Encoding(1, 1, None),
    'mono16': _Encoding(1, 2, None),
    '8uc1': _Encoding(1, 1, None),
    '8uc3': _Encoding(3, 1, (2, 1, 0)),
    '8uc4': _Encoding(4, 1, (2, 1, 0)),
    '16uc1': _Encoding(1, 2, None),
    '16uc3': _Encoding(3, 2, (2, 1, 0)),
    '16uc4': _Encoding(4, 2, (2, 1, 0)),
}

#: Bayer mosaics (``bayer_<pattern>8`` / ``16``): the pattern of the top-left 2x2 block ->
#: OpenCV's demosaicing code of that pattern (the round-trip tests pin the correspondence).
_BAYER = {
    'rggb': cv2.COLOR_BayerRGGB2RGB,
    'bggr': cv2.COLOR_BayerBGGR2RGB,
    'gbrg': cv2.COLOR_BayerGBRG2RGB,
    'grbg': cv2.COLOR_BayerGRBG2RGB,
}

#: Packed YUV 4:2:2 (2 bytes per pixel). ROS ``yuv422`` is UYVY, ``yuv422_yuy2`` is YUYV.
_YUV422 = {
    'yuv422': cv2.COLOR_YUV2RGB_UYVY,
    'uyvy': cv2.COLOR_YUV2RGB_UYVY,
    'yuv422_yuy2': cv2.COLOR_YUV2RGB_YUYV,
    'yuyv': cv2.COLOR_YUV2RGB_YUYV,
}

#: Semi-planar YUV: a Y plane, then one interleaved chroma plane (``step`` = Y row stride).
#: nv21: VU at half width and height (rows of ``step`` bytes); nv24: UV at full resolution
#: (rows of 2 * ``step`` bytes).
_SEMI_PLANAR = ('nv21', 'nv24')

#: Encodings that hold measurements, not a camera image (depth in metres, signed data).
_NOT_IMAGES = re.compile(r'^(8s|16s|32s|32f|64f)c[1-4]$')

#: Encodings accepted by :func:`decode_raw` (case-insensitive).
SUPPORTED_ENCODINGS = (
    'rgb8', 'bgr8', 'rgba8', 'bgra8', 'rgb16', 'bgr16', 'rgba16', 'bgra16', 'mono8', 'mono16',
    '8UC1', '8UC3', '8UC4', '16UC1', '16UC3', '16UC4',
    *(f'bayer_{p}{bits}' for bits in (8, 16) for p in _BAYER), *_YUV422, *_SEMI_PLANAR)


def decode_error(reason: str, message: str) -> DecodeError:
    """Build a :class:`DecodeError` carrying a short ``reason`` kind for skip statistics."""
    err = DecodeError(message)
    err.reason = reason
    return err


def _where(source: str) -> str:
    return f'{source}: ' if source else ''


def _as_bytes(data: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    """View any buffer (bytes, memoryview, array.array, numpy array) as flat uint8."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    if isinstance(data, (list, tuple)):  # some ROS Python bindings hand uint8[] as a list
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(data, dtype=np.uint8)


def _check_pixels(width: int, height: int, max_pixels: int, source: str) -> None:
    if width * height > max_pixels:
        raise decode_error('huge', (
            f'{_where(source)}huge image {width}x{height} ({width * height} pixels) is above '
            f'the limit of {max_pixels} pixels; raise max_pixels if this is intended'))


def _unsupported(encoding: str, source: str) -> DecodeError:
    name = str(encoding).strip().lower()
    if _NOT_IMAGES.match(name):
        return decode_error('depth', (
            f'{_where(source)}image encoding {encoding!r} holds depth or other measurements, '
            f'not a camera image; expected a colour or mono camera encoding: '
            f'{", ".join(SUPPORTED_ENCODINGS)}'))
    return decode_error('encoding', (
        f'{_where(source)}unsupported image encoding {encoding!r}; supported: '
        f'{", ".join(SUPPORTED_ENCODINGS)}'))


def _pixel_rows(buf: np.ndarray, step: int, height: int, row_bytes: int, encoding: str,
                width: int, source: str) -> np.ndarray:
    """Return the (height, row_bytes) pixel bytes of ``height`` rows of ``step`` bytes."""
    if step < row_bytes:
        raise decode_error('size', (
            f'{_where(source)}step {step} is smaller than one row of {width} {encoding} '
            f'pixels ({row_bytes} bytes)'))
    if buf.size < step * height:
        raise decode_error('short', (
            f'{_where(source)}image data has {buf.size} bytes, expected at least step * height '
            f'= {step} * {height} = {step * height}'))
    return buf[:step * height].reshape(height, step)[:, :row_bytes]


def _high_bytes(rows: np.ndarray, is_bigendian: bool) -> np.ndarray:
    # Keeping the most significant byte is exactly value >> 8, with no 16-bit arithmetic.
    return rows[:, 0::2] if is_bigendian else rows[:, 1::2]


def _need_even(width: int, height: int, encoding: str, source: str, rows: bool) -> None:
    if width % 2 or (rows and height % 2):
        what = 'width and height' if rows else 'width'
        raise decode_error('size', (
            f'{_where(source)}{encoding} image of {width}x{height}: its {what} must be even '
            f'(chroma is shared by 2 pixels)'))


def _decode_converted(name: str, encoding: str, width: int, height: int, step: int,
                      buf: np.ndarray, is_bigendian: bool, source: str) -> np.ndarray:
    """Bayer, packed YUV 4:2:2 and semi-planar YUV, through OpenCV's conversions."""
    if name.startswith('bayer_'):
        wide = name.endswith('16')
        rows = _pixel_rows(buf, step, height, width * (2 if wide else 1), encoding, width,
                           source)
        mosaic = np.ascontiguousarray(_high_bytes(rows, is_bigendian) if wide else rows)
        return cv2.cvtColor(mosaic, _BAYER[name[6:10]])
    if name in _YUV422:
        _need_even(width, height, encoding, source, rows=False)
        rows = _pixel_rows(buf, step, height, 2 * width, encoding, width, source)
        return cv2.cvtColor(np.ascontiguousarray(rows).reshape(height, width, 2), _YUV422[name])
    _need_even(width, height, encoding, source, rows=name == 'nv21')
    if name == 'nv21':
        rows = _pixel_rows(buf, step, height * 3 // 2, width, encoding, width, source)
        return cv2.cvtColor(np.ascontiguousarray(rows), cv2.COLOR_YUV2RGB_NV21)
    # nv24: OpenCV has no 4:4:4 semi-planar conversion; pack it as UYVY (chroma shared by each
    # pixel pair) so that every YUV encoding goes through the same OpenCV coefficients.
    luma = _pixel_rows(buf, step, height, width, encoding, width, source)
    chroma = _pixel_rows(buf[step * height:], 2 * step, height, 2 * width, encoding, width,
                         source)
    # each pixel pair takes the U, V of its first pixel (decimation: views, no arithmetic)
    uyvy = np.empty((height, width // 2, 4), np.uint8)
    uyvy[:, :, 0], uyvy[:, :, 2] = chroma[:, 0::4], chroma[:, 1::4]
    uyvy[:, :, 1], uyvy[:, :, 3] = luma[:, 0::2], luma[:, 1::2]
    return cv2.cvtColor(uyvy.reshape(height, width, 2), cv2.COLOR_YUV2RGB_UYVY)


def _is_converted(name: str) -> bool:
    return (name in _YUV422 or name in _SEMI_PLANAR
            or (name.startswith('bayer_') and name[6:10] in _BAYER and name[10:] in ('8', '16')))


def decode_raw(encoding: str, width: int, height: int, step: int,
               data: bytes | bytearray | memoryview | np.ndarray, is_bigendian: bool = False,
               source: str = '', *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """
    Decode the fields of a ``sensor_msgs/msg/Image`` into an HxWx3 uint8 RGB array.

    Every colour or mono camera encoding of ``sensor_msgs/image_encodings``: RGB/BGR(A) 8 and
    16 bit, mono 8/16, Bayer 8/16 in the four patterns, YUV 4:2:2 (``yuv422``/``uyvy``,
    ``yuv422_yuy2``/``yuyv``), ``nv21`` and ``nv24``; depth and other measurement encodings
    are refused (reason ``'depth'``). Rows may be padded (``step`` >= the bytes of one row);
    16-bit values keep their high byte (value >> 8), read in the byte order given by
    ``is_bigendian``. The result is a new C-contiguous, writable array that does not share
    memory with ``data``.
    """
    name = str(encoding).strip().lower()
    spec = _ENCODINGS.get(name)
    if spec is None and not _is_converted(name):
        raise _unsupported(encoding, source)
    width, height, step = int(width), int(height), int(step)
    if width <= 0 or height <= 0:
        raise decode_error('size', (
            f'{_where(source)}image size {width}x{height} is empty; expected width and height '
            f'> 0'))
    _check_pixels(width, height, max_pixels, source)
    buf = _as_bytes(data)
    if spec is None:
        return _decode_converted(name, encoding, width, height, step, buf, bool(is_bigendian),
                                 source)
    row_bytes = width * spec.channels * spec.bytes_per_channel
    rows = _pixel_rows(buf, step, height, row_bytes, encoding, width, source)
    if spec.bytes_per_channel == 2:
        rows = _high_bytes(rows, is_bigendian)
    if spec.rgb_order is None:
        return _stack_rgb(rows, rows, rows)
    pixels = rows.reshape(height, width, spec.channels)
    return _stack_rgb(*(pixels[:, :, c] for c in spec.rgb_order))


def _stack_rgb(red: np.ndarray, green: np.ndarray, blue: np.ndarray) -> np.ndarray:
    """Copy three (strided) HxW planes into a new C-contiguous HxWx3 array."""
    # Plane-by-plane copies run several times faster than fancy indexing or np.repeat.
    out = np.empty(red.shape + (3,), np.uint8)
    out[:, :, 0], out[:, :, 1], out[:, :, 2] = red, green, blue
    return out


def _normalise(img: np.ndarray | None, source: str, max_pixels: int,
               rgb_order: bool = False) -> np.ndarray:
    """
    Turn an ``IMREAD_UNCHANGED`` result (grey/BGR/BGRA, 8 or 16 bit) into RGB uint8.

    ``rgb_order``: the container holds R, G, B in OpenCV's B, G, R places (a publisher that
    declared ``... compressed rgb8``), so the channels are taken as they are.
    """
    if img is None or img.size == 0:
        raise decode_error('corrupt', (
            f'{_where(source)}cannot decode the image bytes (corrupt, truncated or not a '
            f'JPEG/PNG)'))
    _check_pixels(img.shape[1], img.shape[0], max_pixels, source)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise decode_error('depth', (
            f'{_where(source)}unsupported pixel type {img.dtype}; expected 8 or 16 bit'))
    if img.ndim == 2:
        img = img[:, :, None]
    channels = img.shape[2]
    if channels in (1, 2):  # grey, or grey + alpha
        return _stack_rgb(img[:, :, 0], img[:, :, 0], img[:, :, 0])
    if channels in (3, 4):  # BGR or BGRA (or RGB/RGBA, see rgb_order)
        order = (0, 1, 2) if rgb_order else (2, 1, 0)
        return _stack_rgb(*(img[:, :, c] for c in order))
    raise decode_error('depth', f'{_where(source)}unsupported channel count {channels}')


def header_size(buf: np.ndarray) -> tuple[int, int] | None:
    """``(width, height)`` a PNG or JPEG header announces (not decoded), or None."""
    size = declared_size(buf)
    return None if size is None else (size.width, size.height)


def _imdecode(buf: np.ndarray, source: str, max_pixels: int, what: str) -> np.ndarray | None:
    """
    Check the header's size against ``max_pixels`` and the bytes, then decode it.

    Both checks come before the decoder allocates the announced picture: a small file whose
    header lies about its size is refused as 'corrupt' instead of filling ~150 MB.
    """
    size = declared_size(buf)
    if size is not None:
        _check_pixels(size.width, size.height, max_pixels, source)
        if not size.plausible:
            raise decode_error('corrupt', (
                f'{_where(source)}header announces {size.width}x{size.height} pixels but the '
                f'file holds {size.coded} bytes of image data, fewer than the {size.needed} '
                'that size needs (a lying or truncated header); refused before decoding'))
    try:
        return cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise decode_error('corrupt', f'{_where(source)}cannot decode {what}: {err}') from err


#: Containers :func:`decode_compressed` reads ('' = not named, sniffed from the bytes).
COMPRESSED_CODECS = ('', 'jpeg', 'jpg', 'png', 'tiff', 'bmp', 'webp')


class CompressedFormat(NamedTuple):
    """A ``CompressedImage.format`` string, parsed the image_transport way."""

    #: The container: 'jpeg', 'png', ... or '' when the string names none.
    codec: str
    #: The encoding the publisher's raw image had ('' when not given).
    original: str
    #: The encoding of the pixels inside the container ('' when not given: BGR or grey).
    packed: str


def parse_compressed_format(fmt: str, source: str = '') -> CompressedFormat:
    """
    Parse ``'jpeg'`` or image_transport's ``'<encoding>; <codec> compressed <encoding>'``.

    ``compressedDepth`` payloads, depth originals and non-image codecs (video streams) raise
    :class:`DecodeError` saying why.
    """
    text = ' '.join(str(fmt).strip().lower().split())
    if 'compresseddepth' in text:
        raise decode_error('depth', (
            f'{_where(source)}unsupported compressed format {fmt!r}; expected a JPEG or PNG '
            f'colour/grey image (compressedDepth is not an image)'))
    original, _, rest = text.rpartition(';') if ';' in text else ('', '', text)
    words = rest.split()
    codec = words[0] if words and words[0] != 'compressed' else ''
    packed = words[words.index('compressed') + 1] if 'compressed' in words[:-1] else ''
    original = original.strip()
    if _NOT_IMAGES.match(original):
        raise decode_error('depth', (
            f'{_where(source)}compressed image {fmt!r} holds {original} depth/measurements, '
            f'not a camera image'))
    if codec not in COMPRESSED_CODECS:
        raise decode_error('encoding', (
            f'{_where(source)}unsupported compressed format {fmt!r} (codec {codec!r}); '
            f'expected one of {", ".join(c for c in COMPRESSED_CODECS if c)}, optionally as '
            f"'<encoding>; <codec> compressed <encoding>'"))
    return CompressedFormat(codec, original, packed)


def decode_compressed(fmt: str, data: bytes | bytearray | memoryview | np.ndarray,
                      source: str = '', *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """
    Decode a ``sensor_msgs/msg/CompressedImage`` payload (JPEG/PNG/...) into HxWx3 uint8 RGB.

    ``fmt`` is parsed with :func:`parse_compressed_format`; the container type itself is
    sniffed from the bytes. A packed encoding ``rgb8``/``rgba8`` (``'... compressed rgb8'``)
    means the container holds RGB rather than OpenCV's BGR.
    """
    parsed = parse_compressed_format(fmt, source)
    buf = _as_bytes(data)
    if buf.size == 0:
        raise decode_error('empty', f'{_where(source)}compressed image ({fmt!r}) has no bytes')
    img = _imdecode(buf, source, max_pixels, repr(fmt))
    return _normalise(img, source, max_pixels, rgb_order=parsed.packed.startswith('rgb'))


def decode_message(msg: Any, source: str = '', *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """
    Decode an Image or CompressedImage message object (rclpy, rosbags or any look-alike).

    Duck-typed on its fields (``encoding``/``width``/... or ``format``/``data``), so it needs
    no ROS import.
    """
    if hasattr(msg, 'encoding'):
        return decode_raw(msg.encoding, msg.width, msg.height, msg.step, msg.data,
                          bool(msg.is_bigendian), source, max_pixels=max_pixels)
    if hasattr(msg, 'format'):
        return decode_compressed(msg.format, msg.data, source, max_pixels=max_pixels)
    kind = getattr(msg, '__msgtype__', type(msg).__name__)
    raise decode_error('encoding', (
        f'{_where(source)}{kind} is neither a sensor_msgs/Image nor a sensor_msgs/'
        f'CompressedImage'))


def read_image_file(path: str | Path, *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Read a JPEG/PNG file (grey, RGB, RGBA, 8 or 16 bit) into HxWx3 uint8 RGB."""
    path = Path(path)
    source = str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError as err:
        raise decode_error('missing', f'image file {source!r} does not exist') from err
    except OSError as err:
        raise decode_error('missing', f'cannot read image file {source!r}: {err}') from err
    if not raw:
        raise decode_error('empty', f'{source}: image file is empty (0 bytes)')
    img = _imdecode(np.frombuffer(raw, np.uint8), source, max_pixels, 'image file')
    return _normalise(img, source, max_pixels)


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.size == 0:
        raise ValueError(
            f'expected a non-empty HxWx3 uint8 RGB array, got shape {rgb.shape} {rgb.dtype}')
    return rgb


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Sample an RGB image through a Bayer colour filter with ``pattern`` (e.g. 'rggb')."""
    channel = {'r': 0, 'g': 1, 'b': 2}
    out = np.empty(rgb.shape[:2], np.uint8)
    for k, colour in enumerate(pattern):
        dy, dx = divmod(k, 2)
        out[dy::2, dx::2] = rgb[dy::2, dx::2, channel[colour]]
    return out


def _converted_planes(rgb: np.ndarray, name: str) -> list[tuple[np.ndarray, int]]:
    """``(plane rows, stride factor)`` of the Bayer / YUV encodings, 8-bit."""
    height, width = rgb.shape[:2]
    if name.startswith('bayer_'):
        return [(_mosaic(rgb, name[6:10]), 1)]
    if name in _YUV422 or name == 'nv24':
        code = cv2.COLOR_RGB2YUV_YUYV if name in ('yuv422_yuy2', 'yuyv') \
            else cv2.COLOR_RGB2YUV_UYVY
        packed = cv2.cvtColor(rgb, code)
        if name != 'nv24':
            return [(packed.reshape(height, -1), 1)]
        uv = np.repeat(packed[:, :, 0].reshape(height, width // 2, 2), 2, axis=1)
        return [(np.ascontiguousarray(packed[:, :, 1]), 1), (uv.reshape(height, -1), 2)]
    i420 = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420).reshape(-1)
    quarter = height * width // 4
    u = i420[height * width:height * width + quarter].reshape(height // 2, width // 2)
    v = i420[height * width + quarter:].reshape(height // 2, width // 2)
    vu = np.stack([v, u], axis=2).reshape(height // 2, width)
    return [(i420[:height * width].reshape(height, width), 1), (vu, 1)]


def _plain_pixels(rgb: np.ndarray, spec: _Encoding, bigendian: bool) -> np.ndarray:
    """Row bytes of the interleaved RGB/BGR(A)/mono encodings; 16 bit stores value * 257."""
    if spec.rgb_order is None:
        pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)[:, :, None]
    else:
        pixels = np.empty(rgb.shape[:2] + (spec.channels,), np.uint8)
        pixels[:, :, list(spec.rgb_order)] = rgb
        if spec.channels == 4:
            pixels[:, :, 3] = 255
    if spec.bytes_per_channel == 2:
        pixels = (pixels.astype(np.uint16) * 257).astype('>u2' if bigendian else '<u2')
        pixels = pixels.view(np.uint8)
    return pixels.reshape(rgb.shape[0], -1)


def _widen(plane: np.ndarray, bigendian: bool) -> np.ndarray:
    wide = (plane.astype(np.uint16) * 257).astype('>u2' if bigendian else '<u2')
    return wide.view(np.uint8).reshape(plane.shape[0], -1)


def encode_raw(rgb: np.ndarray, encoding: str, *, pad: int = 0,
               bigendian: bool = False) -> tuple[int, bytes]:
    """
    Encode an RGB array as ``sensor_msgs/msg/Image`` data; return ``(step, data)``.

    Grey encodings use the ITU-R 601 luma; 16-bit ones store value * 257 so that >> 8 gives
    it back; Bayer samples the pattern's colour at each pixel; YUV encodings use OpenCV's
    RGB -> YUV conversions. ``pad`` extra bytes end each row (to exercise padded steps);
    ``step`` is the bytes of one (padded) row of the first plane.
    """
    rgb = _check_rgb(rgb)
    name = encoding.lower()
    spec = _ENCODINGS.get(name)
    if spec is None and not _is_converted(name):
        raise ValueError(f'unsupported encoding {encoding!r}; supported: {SUPPORTED_ENCODINGS}')
    if spec is not None:
        planes = [(_plain_pixels(rgb, spec, bigendian), 1)]
    else:
        planes = _converted_planes(rgb, name)
        if name.startswith('bayer_') and name.endswith('16'):
            planes = [(_widen(planes[0][0], bigendian), 1)]
    step = planes[0][0].shape[1] + pad
    chunks = []
    for plane, factor in planes:
        rows = np.zeros((plane.shape[0], factor * step), np.uint8)
        rows[:, :plane.shape[1]] = plane
        chunks.append(rows.tobytes())
    return step, b''.join(chunks)


def encode_compressed(rgb: np.ndarray, fmt: str = 'jpeg', *, quality: int = 95) -> bytes:
    """Encode an RGB array as JPEG or PNG bytes (``fmt`` 'jpeg'/'jpg' or 'png')."""
    rgb = _check_rgb(rgb)
    ext = {'jpeg': '.jpg', 'jpg': '.jpg', 'png': '.png'}.get(fmt.lower())
    if ext is None:
        raise ValueError(f'unsupported compressed format {fmt!r}; expected jpeg or png')
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == '.jpg' else []
    ok, buf = cv2.imencode(ext, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f'OpenCV could not encode a {rgb.shape} image as {fmt!r}')
    return buf.tobytes()
