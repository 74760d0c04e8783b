"""
What the schema says of each field, read once from :mod:`vdna_pr_ros.config`.

A field's help text is the ``#:`` comment above it in the dataclass source (read with
:mod:`ast`, so only comments directly above an annotated field count); its range, choices and
dynamic flag come from :func:`vdna_pr_ros.config.setting`. CLI options
(:mod:`vdna_pr_ros.cli.schema_options`), node parameters (:mod:`vdna_pr_ros.ros.params`) and
``config/vpr_node.yaml`` (:mod:`vdna_pr_ros.config_yaml`) are all generated from these records.
"""

from __future__ import annotations

import ast
import dataclasses
from dataclasses import dataclass
import functools
import inspect
import textwrap
from typing import Any

from vdna_pr_ros.config import Config
from vdna_pr_ros.errors import ConfigError


@dataclass(frozen=True, eq=False)
class SchemaField:
    """One field of one section: its type, default, help text and constraints."""

    section: str
    name: str
    #: bool, int, float, str or list (the type of the default).
    pytype: type
    default: Any
    #: The ``#:`` comment above the field: its help and description.
    text: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()
    node_choices: tuple[str, ...] = ()
    dynamic: bool = False

    @property
    def key(self) -> str:
        """``section.field``: the node parameter name and the YAML path."""
        return f'{self.section}.{self.name}'


def sections() -> dict[str, type]:
    """``{section name: dataclass}`` of the whole schema, in :class:`Config` order."""
    return {f.name: f.default_factory for f in dataclasses.fields(Config)}


@functools.lru_cache(maxsize=None)
def field_help(cls: type) -> dict[str, str]:
    """Return ``{field: text}`` from the ``#:`` comments directly above a dataclass's fields."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    (body,) = ast.parse(source).body
    docs = {}
    for node in body.body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            text = _comment_above(lines, node.lineno - 1)
            if text:
                docs[node.target.id] = text
    return docs


def _comment_above(lines: list[str], row: int) -> str:
    """Join the ``#:`` lines above ``lines[row]``; plain ``#`` notes in between are skipped."""
    parts = []
    row -= 1
    while row >= 0 and lines[row].strip().startswith('#'):
        line = lines[row].strip()
        if line.startswith('#:'):
            parts.insert(0, line[2:].strip())
        row -= 1
    # ``literal`` markup is for Sphinx; help texts and YAML comments show plain words
    return ' '.join(parts).replace('``', '')


@functools.lru_cache(maxsize=None)
def section_fields(section: str) -> tuple[SchemaField, ...]:
    """Return the fields of one section, in declaration order."""
    cls = sections().get(section)
    if cls is None:
        raise ConfigError(f'unknown config section {section!r}; valid: {sorted(sections())}')
    docs, defaults = field_help(cls), cls()
    return tuple(_schema_field(section, f, getattr(defaults, f.name), docs.get(f.name, ''))
                 for f in dataclasses.fields(cls))


def _schema_field(section: str, f: dataclasses.Field, default: Any, text: str) -> SchemaField:
    meta = f.metadata
    lo, hi = meta.get('between') or (None, None)
    return SchemaField(section, f.name, type(default), default, text, lo, hi,
                       meta.get('choices', ()), meta.get('node_choices', ()),
                       meta.get('dynamic', False))


def schema_field(key: str) -> SchemaField:
    """Return the field ``section.field``; ConfigError for a name the schema does not have."""
    section, _, name = key.partition('.')
    for f in section_fields(section):
        if f.name == name:
            return f
    raise ConfigError(f'{key!r} is not a field of the config schema')
