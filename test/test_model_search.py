"""Where a map's model is found: by name and content hash, in the documented order."""

from __future__ import annotations

import pytest

from vdna_pr_ros.backbones.onnx_backbone import file_digest
from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError
from vdna_pr_ros.maps.model_search import (
    check_model, locate_model, MODEL_PATH_ENV, onnx_identity, search_dirs)


@pytest.fixture
def model(tmp_path):
    """Return a model file (its bytes are all its hash depends on) and its backbone id."""
    path = tmp_path / 'models' / 'm.onnx'
    path.parent.mkdir()
    path.write_bytes(b'the model')
    return path, f'onnx:m@{file_digest(path)}'


def test_search_order_map_folder_then_env_then_share(tmp_path, model, monkeypatch):
    """The map's folder comes first, then $VDNA_PR_MODEL_PATH in order; wrong hashes skip."""
    path, ident = model
    monkeypatch.setenv(MODEL_PATH_ENV, f'{tmp_path / "decoy"}:{path.parent}')
    dirs = search_dirs(tmp_path / 'maps' / 'map.pt')
    assert dirs[:3] == [tmp_path / 'maps', tmp_path / 'decoy', path.parent]
    (tmp_path / 'decoy').mkdir()
    (tmp_path / 'decoy' / 'm.onnx').write_bytes(b'another model')  # same name, other hash
    assert locate_model('/elsewhere/m.onnx', ident, tmp_path / 'maps' / 'map.pt',
                        'map') == str(path)
    (tmp_path / 'maps').mkdir()
    beside = tmp_path / 'maps' / 'm.onnx'
    beside.write_bytes(b'the model')
    assert locate_model('/elsewhere/m.onnx', ident, tmp_path / 'maps' / 'map.pt',
                        'map') == str(beside)
    assert locate_model(str(path), ident, None, 'map') == str(path)  # recorded path is here


def test_nothing_found_is_one_line_naming_the_folders(tmp_path, model, monkeypatch):
    """No match anywhere: one line with the model's name, id and the folders searched."""
    _, ident = model
    monkeypatch.setenv(MODEL_PATH_ENV, str(tmp_path / 'none'))
    with pytest.raises(ConfigError, match='which is not here') as err:
        locate_model('/elsewhere/m.onnx', ident, tmp_path / 'map.pt', "map 'x'")
    text = str(err.value)
    assert '\n' not in text and ident in text and str(tmp_path / 'none') in text


def test_given_model_checked_by_hash_and_name(tmp_path, model):
    """Another hash or another name is refused; the same file elsewhere passes."""
    path, ident = model
    check_model(str(path), ident, 'the map')
    other = tmp_path / 'm.onnx'
    other.write_bytes(b'another model')
    with pytest.raises(IncompatibleArtefactError, match='is another model'):
        check_model(str(other), ident, 'the map')
    renamed = tmp_path / 'n.onnx'
    renamed.write_bytes(b'the model')
    with pytest.raises(IncompatibleArtefactError, match='name the file m.onnx'):
        check_model(str(renamed), ident, 'the map')


def test_weights_that_are_no_file_pass_through():
    """Seeds and hub ids are the backbone's to resolve; ids of other kinds are not ONNX."""
    assert locate_model('', 'tiny-random:seed0', None, 'map') == ''
    assert locate_model('3', 'tiny-random:seed3', None, 'map') == '3'
    assert locate_model('facebook/dinov2-base', 'dinov2-vitb14:ab', None, 'map') == \
        'facebook/dinov2-base'
    assert onnx_identity('onnx:mobilenet_v2_1.0_224@ca4f') == ('mobilenet_v2_1.0_224', 'ca4f')
    assert onnx_identity('dinov2-vitb14:ab') is None
