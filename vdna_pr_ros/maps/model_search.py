"""
Where a saved map's model is on this machine: maps name their backbone by file name and hash.

A map records the backbone's ``weights`` as given when it was built (often an absolute path
on another machine) and its ``backbone_id`` (``onnx:<file stem>@<sha256 prefix>`` for ONNX).
The path is only a hint: a run that uses the map finds the model in this order

1. ``--backbone`` / ``backbone.weights`` when the user gives one (checked by name and hash);
2. the recorded path, when it exists here;
3. a file of the recorded name in the map file's folder, then in each folder of
   ``$VDNA_PR_MODEL_PATH`` (``os.pathsep``-separated), then in the package share
   (``share/vdna_pr_ros/models``);

and takes the first whose content hash is the map's. Another model (another hash) is refused
in one line naming both hashes: its descriptors would not be comparable with the map's.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from vdna_pr_ros.backbones.onnx_backbone import file_digest
from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError

LOG = logging.getLogger(__name__)
#: Folders (os.pathsep-separated) searched for a map's model after the map's own folder.
MODEL_PATH_ENV = 'VDNA_PR_MODEL_PATH'
PACKAGE = 'vdna_pr_ros'


def share_models() -> list[Path]:
    """Return the package share's ``models`` folders (sourced install, then plain prefix)."""
    dirs = []
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory(PACKAGE)) / 'models')
    except (ImportError, LookupError, ValueError, OSError):  # OSError: no AMENT_PREFIX_PATH
        pass
    here = Path(__file__).resolve()  # <prefix>/lib/pythonX/site-packages/vdna_pr_ros/maps
    if here.parents[2].name in ('site-packages', 'dist-packages'):
        dirs.append(here.parents[5] / 'share' / PACKAGE / 'models')
    return dirs


def search_dirs(map_path: str | Path | None) -> list[Path]:
    """Return the folders searched for a map's model, in order (see the module docstring)."""
    dirs = [Path(map_path).resolve().parent] if map_path else []
    dirs += [Path(d).expanduser() for d in os.environ.get(MODEL_PATH_ENV, '').split(os.pathsep)
             if d]
    return dirs + share_models()


def onnx_identity(backbone_id: str) -> tuple[str, str] | None:
    """Return ``(file stem, hash)`` of an ONNX backbone id, None for other kinds."""
    kind, _, rest = backbone_id.partition(':')
    stem, at, digest = rest.rpartition('@')
    return (stem, digest) if kind == 'onnx' and at else None


def check_model(weights: str, backbone_id: str, where: str) -> None:
    """Raise IncompatibleArtefactError in one line when ``weights`` is not the map's model."""
    ident = onnx_identity(backbone_id)
    path = Path(weights).expanduser()
    if ident is None or not path.is_file():
        return  # other kinds (and missing files) are checked by the backbone's id
    stem, digest = ident
    found = file_digest(path, len(digest))
    if found != digest:
        raise IncompatibleArtefactError(
            f'{weights!r} is another model than the one {where} was built with (its sha256 '
            f"starts {found}, the map's model {stem}.onnx {digest}): use that model, or "
            'rebuild the map with this one')
    if path.stem != stem:
        raise IncompatibleArtefactError(
            f'{weights!r} has the content of the model {where} was built with but another '
            f'name; a map knows its model by name and hash: name the file {stem}.onnx')


def _matches(path: Path, ident: tuple[str, str] | None) -> bool:
    if not path.exists():
        return False
    if ident is None:
        return True
    return path.is_file() and file_digest(path, len(ident[1])) == ident[1]


def locate_model(recorded: str, backbone_id: str, map_path: str | Path | None,
                 where: str) -> str:
    """
    Return where the map's model is here: the recorded path, or a match found by name + hash.

    Weights of other kinds that name no absolute path (a seed, a hub id) are returned as
    recorded.
    """
    ident = onnx_identity(backbone_id)
    first = Path(recorded).expanduser()
    if not recorded or _matches(first, ident):
        return recorded
    if ident is None and not first.is_absolute():
        return recorded  # a seed or a hub id: the backbone resolves (and reports) those
    dirs = search_dirs(map_path)
    for folder in dirs:
        candidate = folder / first.name
        if candidate != first and _matches(candidate, ident):
            LOG.info('%s: its model %r is not here; using %s (same name and hash)', where,
                     recorded, candidate)
            return str(candidate)
    searched = ', '.join(str(d) for d in dirs) or 'no folder'
    raise ConfigError(
        f'{where} was built with the model {first.name!r} ({backbone_id}), recorded at '
        f'{recorded!r}, which is not here; searched for a file of that name and hash in: '
        f"{searched} (the map's folder, ${MODEL_PATH_ENV}, the package share). Pass "
        '--backbone KIND:PATH (tools) or -p backbone.weights:=PATH (node), or put the model '
        f'in one of those folders')
