"""
A store client in its own process, for test_map_store_processes.py.

``write URI ROBOT N``: add N entries (one per insert, each printed as ``ack ID`` once
acknowledged), flush, close. ``race URI ROBOT ROUNDS GO_DIR``: for each round i, wait for
``GO_DIR/i``, open ``URI#race_i`` at the same moment as the other worker, add one entry,
print ``round i ok``. ``hold URI``: open the store, print ``holding``, wait for stdin to close.
"""

from __future__ import annotations

from pathlib import Path
import sys
import time

import numpy as np

from vdna_pr_ros.maps.store import open_store

DIM, L = 8, 2


def open_(uri: str):
    """Open a store of the test settings."""
    return open_store(uri, dim=DIM, seq_len=L, descriptor_config={'method': 't'},
                      compat={'method': 't'})


def entry(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Return entry ``i``'s descriptor (i in its first element) and stamps."""
    x = np.zeros((1, DIM), np.float32)
    x[0, 0] = i
    return x, np.array([[i, i + 1]], np.int64)


def write(uri: str, robot: str, n: int) -> None:
    """Add ``n`` entries one by one, printing each acknowledged id."""
    store = open_(uri)
    for i in range(n):
        ids = store.add(*entry(i), robot=robot, session=f'{robot}-1')
        print(f'ack {ids[0]} {i}', flush=True)
    store.close()


def race(uri: str, robot: str, rounds: int, go: Path) -> None:
    """Open a fresh collection per round, at the signal, beside the other worker."""
    for i in range(rounds):
        while not (go / str(i)).exists():
            time.sleep(0.005)
        store = open_(f'{uri}#race_{i}')
        store.add(*entry(i), robot=robot, session=f'{robot}-{i}')
        store.close()
        print(f'round {i} ok', flush=True)


def hold(uri: str) -> None:
    """Keep the store open until stdin closes."""
    open_(uri)
    print('holding', flush=True)
    sys.stdin.read()


if __name__ == '__main__':
    mode, args = sys.argv[1], sys.argv[2:]
    if mode == 'write':
        write(args[0], args[1], int(args[2]))
    elif mode == 'race':
        race(args[0], args[1], int(args[2]), Path(args[3]))
    else:
        hold(args[0])
