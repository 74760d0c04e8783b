"""A real ``milvus-lite server`` process on the loopback interface, for the map store tests."""

from __future__ import annotations

import os
from pathlib import Path
import socket
import subprocess
import sys
import time

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """Return a TCP port on the loopback interface that nothing listens on now."""
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


class MilvusServer:
    """``python -m milvus_lite server`` on 127.0.0.1 over ``data_dir`` (the fleet's engine)."""

    def __init__(self, data_dir: Path, log: Path, port: int | None = None) -> None:
        """Start the server and wait until it accepts connections (fails with its log)."""
        self.data_dir, self.log, self.port = data_dir, log, port or free_port()
        with open(log, 'ab') as out:
            self.proc = subprocess.Popen(
                [sys.executable, '-m', 'milvus_lite', 'server', '--data-dir', str(data_dir),
                 '--host', '127.0.0.1', '--port', str(self.port)],
                stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(('127.0.0.1', self.port), timeout=1).close()
                return
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.proc.kill()
                    raise RuntimeError('milvus-lite server did not start: '
                                       + log.read_text(errors='replace'))
                time.sleep(0.2)

    @property
    def uri(self) -> str:
        """Return the store URI of this server (``milvus:http://127.0.0.1:PORT``)."""
        return f'milvus:http://127.0.0.1:{self.port}'

    def stop(self, kill: bool = False) -> None:
        """SIGTERM (or SIGKILL) the server and wait for it."""
        if self.proc.poll() is None:
            self.proc.kill() if kill else self.proc.terminate()
        self.proc.wait(30)


def worker(*args: str) -> list[str]:
    """Return the command line of ``test/store_worker.py`` with ``args``."""
    return [sys.executable, str(REPO / 'test' / 'store_worker.py'), *args]


def worker_env() -> dict:
    """Return the environment a worker needs to import the package from this checkout."""
    return {**os.environ, 'PYTHONPATH': os.pathsep.join(
        [str(REPO), os.environ.get('PYTHONPATH', '')])}
