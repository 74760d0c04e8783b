"""Small failures said in one line: full disks, early Ctrl-C, bad --ros-args, zstd messages."""

from __future__ import annotations

import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import time

from node_support import REPO, T0
import numpy as np
import pytest
from test_save_safety import make_map, small_disk

from vdna_pr_ros.errors import ConfigError, OutputError, SourceError
from vdna_pr_ros.io.bag_writer import write_image_bag
from vdna_pr_ros.io.bagio import unpack_message, ZSTD_MAGIC
from vdna_pr_ros.io.sources import open_source
from vdna_pr_ros.ros.launcher import dds_env
from vdna_pr_ros.ros.params import check_ros_args


def test_full_disk_says_no_space_left(tmp_path):
    """A full disk is named: torch's own text on ENOSPC ("unexpected pos ...") is not."""
    with small_disk(tmp_path / 'disk') as disk:
        with pytest.raises(OutputError, match=r"no space left on the device of '.*disk'"):
            make_map(2000, seed=2).save(disk / 'map.pt')


def _tool_env(domain: int) -> dict:
    """Return a DDS environment whose python3 is this one (as after scripts/env.sh)."""
    env = dds_env(domain)
    env['PATH'] = os.pathsep.join([str(Path(sys.executable).parent), env.get('PATH', '')])
    return env


def _interrupt_early(cmd: list[str], delay: float) -> tuple[int, str]:
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=_tool_env(90), cwd=REPO)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=120)
    return proc.returncode, out


def test_sigint_in_the_first_tenth_of_a_second_prints_no_traceback():
    """
    Get one line and exit 130, or nothing, wherever in a tool's start-up the signal lands.

    While Python itself starts, the launcher has the signal ignored (until its first line of
    Python); the tool then runs on.
    """
    handled = 0
    for delay in np.arange(0.0, 0.11, 0.01):
        rc, out = _interrupt_early([str(REPO / 'bin' / 'vdna-pr-eval'), '--list-methods'],
                                   float(delay))
        assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, (delay, out)
        if rc == 130:
            handled += 1
            assert out.strip() == 'vdna-pr-eval: interrupted while starting', out
        else:  # killed before the shell's trap, or ignored while Python started: ran on
            assert rc in (-signal.SIGINT, 0), (delay, rc, out)
    assert handled, 'no signal in the first 0.1 s was handled'


@pytest.mark.parametrize('args, said', [
    (['-p', 'node.top_k:='], "parameter rule -p 'node.top_k:=' has no NAME:=VALUE"),
    (['-p', 'node.top_k'], "parameter rule -p 'node.top_k' has no NAME:=VALUE"),
    (['--params-file', '/no/such.yaml'], "--params-file '/no/such.yaml' is not a file"),
    (['--params-file'], '--params-file needs a path after it'),
])
def test_bad_ros_args_are_one_line_and_exit_2(args, said):
    with pytest.raises(ConfigError, match=f'bad --ros-args: {said}'.replace('(', r'\(')):
        check_ros_args(['vpr_node', '--ros-args', *args])
    check_ros_args(['vpr_node', '--ros-args', '-p', 'node.top_k:=5', '--', '-p'])
    done = subprocess.run([sys.executable, '-m', 'vdna_pr_ros.ros.vpr_node', '--ros-args',
                           *args], capture_output=True, text=True, env=dds_env(91), cwd=REPO,
                          timeout=120)
    assert done.returncode == 2, done
    lines = (done.stdout + done.stderr).strip().splitlines()
    assert lines == [f'[vpr_node] error: {lines[0].split("error: ", 1)[1]}'], lines
    assert said in lines[0] and 'RCLError' not in lines[0]


def test_bare_mcap_of_a_zstd_per_message_bag_is_decompressed(tmp_path):
    frames = [(T0 + i * 250_000_000, np.full((24, 32, 3), 40 * i, np.uint8)) for i in range(4)]
    bag = tmp_path / 'rec'
    write_image_bag(bag, frames, storage='mcap', zstd_messages=True)
    assert 'compression_mode: message' in (bag / 'metadata.yaml').read_text()
    (storage,) = bag.glob('*.mcap')
    bare = tmp_path / 'alone' / storage.name
    bare.parent.mkdir()
    shutil.copy(storage, bare)  # its metadata.yaml left behind
    assert [int(f.rgb[0, 0, 0]) for f in open_source(bare)] == [0, 40, 80, 120]
    assert [int(f.rgb[0, 0, 0]) for f in open_source(bag)] == [0, 40, 80, 120]


def test_undecompressable_zstd_message_names_the_cause():
    with pytest.raises(SourceError, match=r'compressed \(zstd, per message\).*pass the bag '
                       r'folder with its metadata.yaml'):
        unpack_message(ZSTD_MAGIC + b'not a zstd frame', 'bag x')
    assert unpack_message(b'\x00\x01\x00\x00cdr', 'bag x') == b'\x00\x01\x00\x00cdr'
