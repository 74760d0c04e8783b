"""DINOv2 backbone: both weight layouts, key conversion, pos-embed resampling, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file, save_file
import torch
import torch.nn.functional as F

from vdna_pr_ros.backbones.dinov2 import (
    Dinov2Backbone, make_random_dinov2_checkpoint, MEAN, preprocess, random_official_state_dict,
    STD, write_random_hf_dinov2)
from vdna_pr_ros.errors import BackboneError, ConfigError

SMALL = {'depth': 2, 'hidden': 128}  # 2 heads of 64, real key layout


def _images(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (180, 320, 3), dtype=np.uint8),
            rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)]


def _official_reference(state: dict, pixels: torch.Tensor) -> list[torch.Tensor]:
    """Run the official DINOv2 forward (facebookresearch layout) on raw state-dict tensors."""
    d = state['cls_token'].shape[-1]
    heads = d // 64
    x = F.conv2d(pixels, state['patch_embed.proj.weight'], state['patch_embed.proj.bias'],
                 stride=14)
    b, _, side, _ = x.shape
    x = x.flatten(2).transpose(1, 2)
    pos = state['pos_embed']
    m = int(round((pos.shape[1] - 1) ** 0.5))
    grid = pos[:, 1:].reshape(1, m, m, d).permute(0, 3, 1, 2)
    if side != m and 'register_tokens' in state:
        grid = F.interpolate(grid, size=(side, side), mode='bicubic', antialias=True)
    elif side != m:
        grid = F.interpolate(grid, scale_factor=((side + 0.1) / m,) * 2, mode='bicubic')
    x = torch.cat([state['cls_token'].expand(b, -1, -1) + pos[:, :1],
                   x + grid.flatten(2).transpose(1, 2)], dim=1)
    if 'register_tokens' in state:
        x = torch.cat([x[:, :1], state['register_tokens'].expand(b, -1, -1), x[:, 1:]], dim=1)
    n, outs, depth = x.shape[1], [], 1 + max(int(k.split('.')[1]) for k in state
                                             if k.startswith('blocks.'))
    for i in range(depth):
        p = {k[len(f'blocks.{i}.'):]: v for k, v in state.items() if k.startswith(f'blocks.{i}.')}
        h = F.layer_norm(x, (d,), p['norm1.weight'], p['norm1.bias'], 1e-6)
        qkv = F.linear(h, p['attn.qkv.weight'], p['attn.qkv.bias'])
        q, k, v = qkv.reshape(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
        attn = torch.softmax(q @ k.transpose(-2, -1) * (d // heads) ** -0.5, dim=-1) @ v
        attn = F.linear(attn.transpose(1, 2).reshape(b, n, d), p['attn.proj.weight'],
                        p['attn.proj.bias'])
        x = x + p['ls1.gamma'] * attn
        h = F.layer_norm(x, (d,), p['norm2.weight'], p['norm2.bias'], 1e-6)
        if 'mlp.w12.weight' in p:
            x1, x2 = F.linear(h, p['mlp.w12.weight'], p['mlp.w12.bias']).chunk(2, dim=-1)
            h = F.linear(F.silu(x1) * x2, p['mlp.w3.weight'], p['mlp.w3.bias'])
        else:
            h = F.linear(F.gelu(F.linear(h, p['mlp.fc1.weight'], p['mlp.fc1.bias'])),
                         p['mlp.fc2.weight'], p['mlp.fc2.bias'])
        x = x + p['ls2.gamma'] * h
        outs.append(x.transpose(1, 2))
    return outs


def test_hf_folder_loads_with_right_shapes(tmp_path):
    folder = write_random_hf_dinov2(tmp_path / 'hf', **SMALL)
    assert json.loads((folder / 'config.json').read_text())['model_type'] == 'dinov2'
    assert 'encoder.layer.0.attention.attention.query.weight' in load_file(
        folder / 'model.safetensors')  # the facebook/dinov2-* hub file layout
    bb = Dinov2Backbone(str(folder), arch='auto')
    acts = bb.forward(_images())
    assert bb.layer_names == ('block1', 'block2') and bb.neurons_per_layer == (128, 128)
    assert [a.shape for a in acts] == [torch.Size([2, 128, 257])] * 2
    assert all(a.dtype == torch.float32 and a.is_contiguous() for a in acts)
    assert bb.backbone_id.startswith('dinov2-custom-h128-d2:') and len(bb.backbone_id) == 34
    acts[0].add_(1.0)  # ordinary tensors, not inference-mode ones


def test_official_pth_loads_and_matches_reference_forward(tmp_path):
    path = make_random_dinov2_checkpoint(tmp_path / 'dinov2_vitb14_pretrain.pth', **SMALL)
    bb = Dinov2Backbone(str(path), arch='auto', layers=['block2', 'block1'])
    images = _images()
    acts = bb.forward(images)
    assert bb.layer_names == ('block2', 'block1') and bb.n_positions == 257
    ref = _official_reference(torch.load(path, weights_only=True), bb.preprocess(images))
    torch.testing.assert_close(acts[0], ref[1], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(acts[1], ref[0], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize('arch,registers,fmt', [
    ('vitb14', 0, 'safetensors'), ('vitg14', 0, 'bin'), ('vitb14', 4, 'safetensors')])
def test_same_weights_in_both_layouts_give_same_activations(tmp_path, arch, registers, fmt):
    args = {'arch': arch, 'registers': registers, 'seed': 3, **SMALL}
    pth = make_random_dinov2_checkpoint(tmp_path / 'w.pth', **args)
    folder = write_random_hf_dinov2(tmp_path / 'hf', weights_format=fmt, **args)
    from_pth = Dinov2Backbone(str(pth), arch='auto')
    from_hf = Dinov2Backbone(str(folder), arch='auto')
    assert from_pth.arch == from_hf.arch
    assert from_pth.n_positions == from_hf.n_positions == 257 + registers
    images = _images(1)
    for a, b, r in zip(from_pth.forward(images), from_hf.forward(images),
                       _official_reference(torch.load(pth, weights_only=True),
                                           from_pth.preprocess(images))):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a, r, atol=1e-4, rtol=1e-4)


def test_pos_embed_resampled_from_518_pretraining(tmp_path):
    state = random_official_state_dict(**SMALL)
    assert state['pos_embed'].shape == (1, 37 * 37 + 1, 128)
    path = make_random_dinov2_checkpoint(tmp_path / 'w.pth', **SMALL)
    image = [np.full((300, 200, 3), 128, np.uint8)]
    for size, tokens in ((224, 257), (518, 1370), (140, 101)):
        bb = Dinov2Backbone(str(path), arch='auto', layers=['block1'], image_size=size)
        (act,) = bb.forward(image)
        assert act.shape == (1, 128, tokens) and bb.n_positions == tokens
        ref = _official_reference(state, bb.preprocess(image))[0]
        torch.testing.assert_close(act, ref, atol=1e-4, rtol=1e-4)


def test_vitb14_shapes_at_224(tmp_path):
    path = make_random_dinov2_checkpoint(tmp_path / 'dinov2_vitb14_pretrain.pth', 'vitb14')
    bb = Dinov2Backbone(str(path))
    acts = bb.forward([np.zeros((240, 320, 3), np.uint8)])
    assert bb.arch == 'vitb14' and bb.layer_names == tuple(f'block{i}' for i in range(1, 13))
    assert bb.n_neurons == 12 * 768 == 9216
    assert [a.shape for a in acts] == [torch.Size([1, 768, 257])] * 12
    assert all(torch.isfinite(a).all() for a in acts)
    assert bb.backbone_id.startswith('dinov2-vitb14:')


def test_preprocess_resizes_and_normalises():
    img = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    x = preprocess([img, np.zeros((50, 70, 3), np.uint8)], 224)
    assert x.shape == (2, 3, 224, 224) and x.dtype == torch.float32
    want = (img / 255.0 - np.array(MEAN)) / np.array(STD)
    np.testing.assert_allclose(x[0].permute(1, 2, 0).numpy(), want, atol=1e-5)
    np.testing.assert_allclose(x[1, :, 0, 0].numpy(), -np.array(MEAN) / np.array(STD), atol=1e-5)


def test_hub_id_found_in_local_cache(tmp_path, monkeypatch):
    from huggingface_hub import constants

    repo = tmp_path / 'hub' / 'models--facebook--dinov2-tiny-test'
    write_random_hf_dinov2(repo / 'snapshots' / ('a' * 40), **SMALL)
    (repo / 'refs').mkdir()
    (repo / 'refs' / 'main').write_text('a' * 40)
    monkeypatch.setattr(constants, 'HF_HUB_CACHE', str(tmp_path / 'hub'))
    bb = Dinov2Backbone('facebook/dinov2-tiny-test', arch='auto', layers=['block1'])
    assert bb.forward(_images())[0].shape == (2, 128, 257)


def test_hub_id_not_cached(tmp_path, monkeypatch):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, 'HF_HUB_CACHE', str(tmp_path / 'empty'))
    with pytest.raises(BackboneError, match=r"'facebook/dinov2-base' are not in the local HF "
                       r'cache.*hf download facebook/dinov2-base.*huggingface-cli download.*'
                       r'dinov2_vitb14_pretrain\.pth'):
        Dinov2Backbone('facebook/dinov2-base')


def test_bad_paths_and_files(tmp_path):
    with pytest.raises(BackboneError, match=r'no such file or directory.*config\.json.*'
                       r'dinov2_vitb14_pretrain\.pth'):
        Dinov2Backbone(str(tmp_path / 'missing.pth'))
    onnx = tmp_path / 'model.onnx'
    onnx.write_bytes(b'\x08\x06\x12\x07pytorch')
    with pytest.raises(BackboneError, match=r'is an ONNX file.*onnx backbone kind'):
        Dinov2Backbone(str(onnx))
    junk = tmp_path / 'junk.pth'
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(BackboneError, match=r'cannot be read as a PyTorch checkpoint'):
        Dinov2Backbone(str(junk))
    torch.save({'weight': torch.zeros(3)}, tmp_path / 'other.pth')
    with pytest.raises(BackboneError, match=r'not an official DINOv2 checkpoint: it has no '
                       r"'cls_token'"):
        Dinov2Backbone(str(tmp_path / 'other.pth'))
    (tmp_path / 'empty_dir').mkdir()
    with pytest.raises(BackboneError, match=r'not a HuggingFace DINOv2 folder: expected '
                       r'config\.json and model\.safetensors'):
        Dinov2Backbone(str(tmp_path / 'empty_dir'))


def test_bad_arch_layers_and_image_size(tmp_path):
    path = make_random_dinov2_checkpoint(tmp_path / 'w.pth', **SMALL)
    folder = write_random_hf_dinov2(tmp_path / 'hf', **SMALL)
    with pytest.raises(BackboneError, match=r"unknown DINOv2 arch 'vitx14'; expected one of"):
        Dinov2Backbone(str(path), arch='vitx14')
    for source in (path, folder):
        with pytest.raises(BackboneError, match=r'hidden size 128, depth 2.*contradicts arch '
                           r"'vitb14' \(hidden 768, depth 12, 12 heads\)"):
            Dinov2Backbone(str(source), arch='vitb14')
    for name in ('block3', 'layer1', 'block0'):
        with pytest.raises(BackboneError, match=rf"unknown DINOv2 layer '{name}'; expected "
                           r'block1\.\.block2'):
            Dinov2Backbone(str(path), arch='auto', layers=[name])
    with pytest.raises(ConfigError, match=r'image_size 225 must be a positive multiple of 14'):
        Dinov2Backbone(str(path), arch='auto', image_size=225)


def _save_state(tmp_path: Path, state: dict) -> str:
    path = tmp_path / 'edited.pth'
    torch.save(state, path)
    return str(path)


def test_strict_official_checkpoint_checks(tmp_path):
    state = random_official_state_dict(**SMALL)
    missing = {k: v for k, v in state.items() if k != 'blocks.1.ls2.gamma'}
    with pytest.raises(BackboneError, match=r'does not match DINOv2 custom-h128-d2.*1 missing: '
                       r".*'encoder\.layer\.1\.layer_scale2\.lambda1'"):
        Dinov2Backbone(_save_state(tmp_path, missing), arch='auto')
    extra = {**state, 'blocks.0.attn.rope.freqs': torch.zeros(4)}
    with pytest.raises(BackboneError, match=r'1 unexpected: .*encoder\.layer\.0\.attn\.rope'):
        Dinov2Backbone(_save_state(tmp_path, extra), arch='auto')
    bad = {**state, 'blocks.1.attn.qkv.weight': torch.zeros(3 * 128, 64)}
    with pytest.raises(BackboneError, match=r'shape mismatch: .*layer\.1\.attention.*\(128, 64\)'
                       r' != \(128, 128\)'):
        Dinov2Backbone(_save_state(tmp_path, bad), arch='auto')


def test_strict_hf_folder_checks(tmp_path):
    folder = write_random_hf_dinov2(tmp_path / 'hf', **SMALL)
    tensors = load_file(folder / 'model.safetensors')
    del tensors['encoder.layer.1.norm2.bias']
    save_file(tensors, str(folder / 'model.safetensors'), metadata={'format': 'pt'})
    with pytest.raises(BackboneError, match=r'does not match DINOv2 custom-h128-d2.*missing.*'
                       r'encoder\.layer\.1\.norm2\.bias'):
        Dinov2Backbone(str(folder), arch='auto')
