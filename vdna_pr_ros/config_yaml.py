"""
Render ``config/vpr_node.yaml``, the node's parameters file, from the config schema.

Regenerate the committed file after changing :mod:`vdna_pr_ros.config`::

    python -m vdna_pr_ros.config_yaml > config/vpr_node.yaml

(test/test_config.py fails while the committed file differs from what this renders.) Needs
no ROS installation: the schema alone says every value, description, range and flag.
"""

from __future__ import annotations

import sys
from typing import Any

from vdna_pr_ros.config import NODE_SECTIONS
from vdna_pr_ros.config_fields import SchemaField, section_fields

HEADER = (
    '# Parameters of vpr_node (vdna_pr_ros). Generated from vdna_pr_ros/config.py by',
    '#   python -m vdna_pr_ros.config_yaml > config/vpr_node.yaml',
    '# Load with',
    '#   ros2 run vdna_pr_ros vpr_node --ros-args --params-file config/vpr_node.yaml',
    '# [ro] = read-only: set it at start-up, a change needs a restart.',
)


def render() -> str:
    """Every node parameter with its default and description, as a ROS params file."""
    lines = [*HEADER, '/**:', '  ros__parameters:']
    for section in NODE_SECTIONS:
        lines.append(f'    {section}:')
        for f in section_fields(section):
            lines.extend(_comment(_notes(f)))
            lines.append(f'      {f.name}: {_yaml_value(f.default)}')
    return '\n'.join(lines) + '\n'


def _notes(f: SchemaField) -> str:
    """Return the field's help, then what the node accepts and whether it may change live."""
    notes = [f.text.rstrip('.') + '.']
    if f.node_choices:
        notes.append(f'One of: {", ".join(f.node_choices)}.')
    elif f.lo is not None:
        notes.append(f'Range [{f.lo:g}, {f.hi:g}].')
    if not f.dynamic:
        notes.append('[ro]')
    return ' '.join(notes)


def _comment(text: str, width: int = 84) -> list[str]:
    out, line = [], ''
    for word in text.split():
        if line and len(line) + 1 + len(word) > width:
            out.append(f'      # {line}')
            line = word
        else:
            line = f'{line} {word}'.strip()
    return out + [f'      # {line}']


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return "''" if not value else f"'{value}'"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list):
        return '[' + ', '.join(f"'{v}'" for v in value) + ']'
    return str(value)


def main() -> int:
    """Write the rendered file to stdout."""
    sys.stdout.write(render())
    return 0


if __name__ == '__main__':
    sys.exit(main())
