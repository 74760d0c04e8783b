"""
Read user files that may hold pickles without ever running code from them.

Pickles name functions that the loader calls; a crafted file names ``os.system``. Torch files
go through ``torch.load(weights_only=True)`` (which refuses such names); its refusal is a
page of advice with terminal colour codes, which :func:`load_error_text` turns into one line.
VPR-Bench ground truth is a pickled numpy object array: :func:`load_npy` rebuilds it with an
unpickler that knows only numpy's array, dtype and scalar constructors (lists, ints, strings
and tuples need no names at all), so any other name is refused before anything is called.
"""

from __future__ import annotations

from pathlib import Path
import pickle
import re

import numpy as np
import numpy._core.multiarray as _multiarray

#: Terminal escape sequences (colours, bold) some libraries put into exception text.
_ANSI = re.compile(r'\x1b\[[0-9;?]*[ -/]*[@-~]')
#: torch's weights-only refusal names the blocked global as "GLOBAL module.name".
_GLOBAL = re.compile(r'GLOBAL\s+([\w.]+)')
#: The only names a numpy object array's pickle needs (numpy 1 wrote numpy.core.*).
_NUMPY_NAMES = {
    (module, name): value
    for module in ('numpy.core.multiarray', 'numpy._core.multiarray')
    for name, value in (('_reconstruct', _multiarray._reconstruct),
                        ('scalar', _multiarray.scalar))
}
_NUMPY_NAMES.update({('numpy', 'ndarray'): np.ndarray, ('numpy', 'dtype'): np.dtype})


class RefusedPickle(pickle.UnpicklingError):
    """A pickle names a callable outside the allowed set; nothing from it was called."""

    def __init__(self, name: str):
        super().__init__(f'it holds a pickled Python object ({name}) that loading would '
                         'execute; refused without running it')
        self.name = name


def one_line(text: str, limit: int = 300) -> str:
    """Return ``text`` without colour codes, its whitespace runs as single spaces, cut short."""
    flat = ' '.join(_ANSI.sub('', str(text)).split())
    return flat if len(flat) <= limit else flat[:limit - 3] + '...'


def load_error_text(err: BaseException) -> str:
    """Say in one line why a file could not be loaded (a refused pickle named as such)."""
    if isinstance(err, RefusedPickle):
        return str(err)
    text = _ANSI.sub('', str(err))
    if isinstance(err, pickle.UnpicklingError) and 'weights only' in text.lower():
        found = _GLOBAL.search(text)
        return str(RefusedPickle(found.group(1) if found else 'an unsupported global'))
    return f'{type(err).__name__}: {one_line(text)}'


class _NumpyOnly(pickle.Unpickler):
    """An unpickler that resolves numpy's array constructors and nothing else."""

    def find_class(self, module: str, name: str):
        try:
            return _NUMPY_NAMES[(module, name)]
        except KeyError:
            raise RefusedPickle(f'{module}.{name}') from None


def _header(file) -> tuple[tuple, bool, np.dtype]:
    version = np.lib.format.read_magic(file)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(file)
    return np.lib.format.read_array_header_2_0(file)


def load_npy(path: str | Path) -> np.ndarray:
    """
    Read a ``.npy`` file, object arrays included, without executing code from it.

    Raises :class:`RefusedPickle` for a pickle naming anything but numpy arrays, and
    ``ValueError`` / ``pickle.UnpicklingError`` / ``EOFError`` for files that are not ``.npy``.
    """
    with open(path, 'rb') as file:
        shape, _, dtype = _header(file)
        if not dtype.hasobject:
            file.seek(0)
            return np.load(file, allow_pickle=False)
        array = _NumpyOnly(file, encoding='ASCII').load()
    if not isinstance(array, np.ndarray) or array.shape != tuple(shape):
        raise ValueError(f'the pickled data is not the {tuple(shape)} array its header announces')
    return array
