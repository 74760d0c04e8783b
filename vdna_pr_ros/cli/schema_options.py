"""
CLI options generated from the config schema: one option per chosen field.

A tool names the fields (``backbone.arch``) or whole sections (``matching``) it offers; each
becomes ``--field-name`` (or a chosen flag) with the field's type, choices and, as help, the
``#:`` comment of :mod:`vdna_pr_ros.config`. Given options override the YAML file's values.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any, Iterable

from vdna_pr_ros.config import Config
from vdna_pr_ros.config_fields import schema_field, SchemaField, section_fields


@dataclass(frozen=True)
class SchemaOption:
    """One command-line option that sets one schema field."""

    field: SchemaField
    flag: str

    @property
    def key(self) -> str:
        """``section.field`` of the field the option sets."""
        return self.field.key

    @property
    def dest(self) -> str:
        """Name the attribute of the parsed namespace."""
        return self.flag[2:].replace('-', '_')


def schema_options(*names: str, flags: dict[str, str] | None = None,
                   ) -> tuple[SchemaOption, ...]:
    """
    Options for ``names``: ``section.field`` keys or section names (all of its fields).

    ``flags`` renames an option (``{'verify.top_k': '--verify-top-k'}``) where the plain
    ``--top-k`` would be ambiguous; otherwise the flag is the field name with dashes.
    """
    flags = flags or {}
    fields = [f for name in names
              for f in ((schema_field(name),) if '.' in name else section_fields(name))]
    return tuple(SchemaOption(f, flags.get(f.key, '--' + f.name.replace('_', '-')))
                 for f in fields)


def add_schema_options(group: Any, options: Iterable[SchemaOption]) -> None:
    """Add each option to ``group`` (a parser or an argument group); unset ones stay None."""
    for option in options:
        group.add_argument(option.flag, dest=option.dest, default=None,
                           help=help_text(option.field), **_value_kwargs(option.field))


def apply_schema_options(args: argparse.Namespace, cfg: Config,
                         options: Iterable[SchemaOption]) -> Config:
    """Write every option given on the command line into ``cfg``; return ``cfg``."""
    for option in options:
        value = getattr(args, option.dest, None)
        if value is not None:
            setattr(getattr(cfg, option.field.section), option.field.name, value)
    return cfg


def option_names(options: Iterable[SchemaOption]) -> dict[str, str]:
    """``{section.field: flag}``: how a field is shown to the user who set it."""
    return {option.key: option.flag for option in options}


def _value_kwargs(f: SchemaField) -> dict[str, Any]:
    """add_argument's keywords that parse one value of the field's type."""
    if f.pytype is bool:
        return {'action': argparse.BooleanOptionalAction}
    if f.pytype is list:
        return {'type': _comma_list, 'metavar': 'A,B,...'}
    kwargs: dict[str, Any] = {'type': f.pytype}
    if f.choices:
        kwargs['choices'] = f.choices
    return kwargs


def _comma_list(text: str) -> list[str]:
    return [item.strip() for item in text.split(',') if item.strip()]


def help_text(f: SchemaField) -> str:
    """Return the field's ``#:`` text, key and schema default (``%`` escaped for argparse)."""
    text = f'{f.text.rstrip(".")} [{f.key}; default {_shown(f.default)}]'
    return text.replace('%', '%%')


def _shown(value: Any) -> str:
    if isinstance(value, list):
        return ','.join(value) if value else "''"
    if isinstance(value, str):
        return repr(value)
    return str(value).lower() if isinstance(value, bool) else str(value)
