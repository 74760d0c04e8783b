"""
DINOv2 ViT/14 backbone on HuggingFace transformers' ``Dinov2Model``.

Weights come from a HuggingFace-format folder, a hub id found in the local HF cache, or an
official facebookresearch checkpoint (``dinov2_vitb14_pretrain.pth`` layout), which is converted
to the HF layout and loaded strictly. Layers ``block1`` .. ``blockN`` are the outputs of the
transformer blocks (before the final layernorm) over all tokens: CLS, registers if any, patches.
"""

from __future__ import annotations

from dataclasses import dataclass
import hashlib
import json
import logging
from pathlib import Path
import re
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from vdna_pr_ros.artefacts import atomic_path
from vdna_pr_ros.backbones.base import Backbone, check_images
from vdna_pr_ros.errors import BackboneError, ConfigError
from vdna_pr_ros.safe_load import load_error_text

logger = logging.getLogger(__name__)

PATCH = 14
#: Every DINOv2 size uses 64-dimensional attention heads; heads = hidden // 64.
HEAD_DIM = 64
#: Official pretraining resolution 518 px = 37 x 37 patches (pos_embed of 1 + 37 * 37 tokens).
PRETRAIN_SIZE = 518
MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
HF_WEIGHT_GLOBS = ('model.safetensors', 'model-*-of-*.safetensors',
                   'pytorch_model.bin', 'pytorch_model-*-of-*.bin')
OFFICIAL_URL = 'https://dl.fbaipublicfiles.com/dinov2/dinov2_{a}/dinov2_{a}_pretrain.pth'


@dataclass(frozen=True)
class Dinov2Spec:
    """Shape facts of a DINOv2 network, read from weights or from an arch name."""

    hidden: int
    depth: int
    swiglu: bool
    registers: int = 0
    #: Side of the pretraining patch grid (37 for 518 px).
    grid: int = PRETRAIN_SIZE // PATCH
    heads: int = 0

    @property
    def n_heads(self) -> int:
        """Attention heads (explicit, or hidden // 64 as in every DINOv2 size)."""
        return self.heads or self.hidden // HEAD_DIM

    @property
    def ffn_hidden(self) -> int:
        """Width of the FFN hidden layer (SwiGLU keeps 2/3 of 4 x hidden, rounded up to 8)."""
        width = 4 * self.hidden
        return (int(width * 2 / 3) + 7) // 8 * 8 if self.swiglu else width

    def size_name(self) -> str:
        """Return the official size name (vitb14, ...) or a custom-... name for other shapes."""
        for name, spec in ARCHS.items():
            if (spec.hidden, spec.depth, spec.swiglu, spec.n_heads) == (
                    self.hidden, self.depth, self.swiglu, self.n_heads):
                return name
        return f'custom-h{self.hidden}-d{self.depth}' + ('-swiglu' if self.swiglu else '')

    def name(self) -> str:
        """Return the size name plus the register suffix of the official names (_reg4)."""
        return self.size_name() + (f'_reg{self.registers}' if self.registers else '')


#: Official sizes (dinov2/models/vision_transformer.py: vit_small/base/large/giant2, patch 14).
ARCHS = {
    'vits14': Dinov2Spec(hidden=384, depth=12, swiglu=False),
    'vitb14': Dinov2Spec(hidden=768, depth=12, swiglu=False),
    'vitl14': Dinov2Spec(hidden=1024, depth=24, swiglu=False),
    'vitg14': Dinov2Spec(hidden=1536, depth=40, swiglu=True),
}
ARCH_CHOICES = (*ARCHS, 'auto')

# Official block key -> HF key templates; 'hub' is the on-disk layout of facebook/dinov2-* repos
# (and transformers 4.x module names), 'v5' the module names of transformers 5.
_BLOCK_NAMES = {
    'hub': {'q': 'attention.attention.query', 'k': 'attention.attention.key',
            'v': 'attention.attention.value', 'proj': 'attention.output.dense',
            'w12': ('mlp.weights_in',), 'w3': 'mlp.weights_out'},
    'v5': {'q': 'attention.q_proj', 'k': 'attention.k_proj', 'v': 'attention.v_proj',
           'proj': 'attention.o_proj', 'w12': ('mlp.gate_proj', 'mlp.up_proj'),
           'w3': 'mlp.down_proj'},
}
_TOP_LEVEL = {
    'cls_token': 'embeddings.cls_token',
    'mask_token': 'embeddings.mask_token',
    'pos_embed': 'embeddings.position_embeddings',
    'register_tokens': 'embeddings.register_tokens',
    'patch_embed.proj.weight': 'embeddings.patch_embeddings.projection.weight',
    'patch_embed.proj.bias': 'embeddings.patch_embeddings.projection.bias',
    'norm.weight': 'layernorm.weight',
    'norm.bias': 'layernorm.bias',
}
_SAME_IN_BLOCK = {'norm1': 'norm1', 'norm2': 'norm2', 'ls1.gamma': 'layer_scale1.lambda1',
                  'ls2.gamma': 'layer_scale2.lambda1', 'mlp.fc1': 'mlp.fc1', 'mlp.fc2': 'mlp.fc2'}
_BLOCK_KEY = re.compile(r'^blocks\.(\d+)\.(.+)$')
_CHUNKED_KEY = re.compile(r'^blocks\.\d+\.(\d+\.[a-z].*)$')
_HUB_ID = re.compile(r'^[A-Za-z0-9][\w.-]*/[\w.-]+$')


def how_to_get_weights(arch: str = 'vitb14') -> str:
    """Return the advice appended to every missing-weights message."""
    hub = {'vits14': 'small', 'vitb14': 'base', 'vitl14': 'large', 'vitg14': 'giant'}.get(
        arch, 'base')
    url = OFFICIAL_URL.format(a=arch if arch in ARCHS else 'vitb14')
    return (f'on a machine with internet run `hf download facebook/dinov2-{hub}` (or '
            f'`huggingface-cli download facebook/dinov2-{hub}`) and copy its HF cache folder '
            '(~/.cache/huggingface/hub, or set HF_HOME) or the downloaded folder here, or pass '
            f'the official checkpoint file ({url})')


# ----------------------------------------------------------------------------- conversion


def official_to_hf(state: dict[str, torch.Tensor], naming: str = 'v5') -> dict[str, torch.Tensor]:
    """
    Convert an official DINOv2 state dict to HF Dinov2Model keys (split qkv, rename).

    ``naming`` is ``'v5'`` (module names of transformers 5) or ``'hub'`` (the file layout of
    the facebook/dinov2-* hub repositories). Unknown keys are kept as they are so that the
    strict check reports them.
    """
    names = _BLOCK_NAMES[naming]
    out = {}
    for key, value in state.items():
        match = _BLOCK_KEY.match(key)
        if key in _TOP_LEVEL:
            out[_TOP_LEVEL[key]] = value
        elif match is None:
            out[key] = value
        else:
            _convert_block_key(out, f'encoder.layer.{match.group(1)}.', match.group(2), value,
                               names)
    return out


def _convert_block_key(out: dict, prefix: str, rest: str, value: torch.Tensor,
                       names: dict) -> None:
    module, _, param = rest.rpartition('.')
    if module == 'attn.qkv':
        # Official attention reshapes qkv output as (3, heads, head_dim): rows are [q; k; v].
        for part, chunk in zip('qkv', value.chunk(3, dim=0)):
            out[f'{prefix}{names[part]}.{param}'] = chunk.contiguous()
    elif module == 'attn.proj':
        out[f'{prefix}{names["proj"]}.{param}'] = value
    elif module == 'mlp.w12':
        # SwiGLU: the first half of w12 goes through SiLU (gate), the second half multiplies it.
        targets = names['w12']
        chunks = value.chunk(len(targets), dim=0) if len(targets) > 1 else (value,)
        for target, chunk in zip(targets, chunks):
            out[f'{prefix}{target}.{param}'] = chunk.contiguous()
    elif module == 'mlp.w3':
        out[f'{prefix}{names["w3"]}.{param}'] = value
    elif rest in _SAME_IN_BLOCK:
        out[prefix + _SAME_IN_BLOCK[rest]] = value
    elif module in _SAME_IN_BLOCK:
        out[f'{prefix}{_SAME_IN_BLOCK[module]}.{param}'] = value
    else:
        out[f'{prefix}{rest}'] = value


def spec_from_official(state: dict[str, torch.Tensor], source: str) -> Dinov2Spec:
    """Infer hidden size, depth, FFN type, registers and pretraining grid from a checkpoint."""
    for key in ('cls_token', 'pos_embed', 'patch_embed.proj.weight'):
        if key not in state:
            raise BackboneError(
                f'{source!r} is not an official DINOv2 checkpoint: it has no {key!r} key (first '
                f'keys: {sorted(state)[:5]}); expected the dinov2_vit*14_pretrain.pth layout; '
                + how_to_get_weights())
    hidden = int(state['cls_token'].shape[-1])
    patch = tuple(state['patch_embed.proj.weight'].shape[-2:])
    if patch != (PATCH, PATCH):
        raise BackboneError(f'{source!r}: patch size {patch}, expected ({PATCH}, {PATCH}) '
                            '(DINOv2 ViT-*/14 checkpoints)')
    blocks = {int(m.group(1)) for m in map(_BLOCK_KEY.match, state) if m}
    n_pos = int(state['pos_embed'].shape[1]) - 1
    grid = int(round(n_pos ** 0.5))
    if not blocks or grid * grid != n_pos or hidden % HEAD_DIM:
        raise BackboneError(
            f'{source!r}: unexpected shapes (hidden {hidden}, blocks {sorted(blocks)[:3]}..., '
            f'{n_pos} positional patches); expected a square pos_embed grid, a hidden size '
            f'that is a multiple of {HEAD_DIM} and blocks.N.* keys')
    registers = int(state['register_tokens'].shape[1]) if 'register_tokens' in state else 0
    return Dinov2Spec(hidden=hidden, depth=max(blocks) + 1, grid=grid, registers=registers,
                      swiglu='blocks.0.mlp.w12.weight' in state)


def check_arch(spec: Dinov2Spec, arch: str, source: str) -> None:
    """Raise BackboneError when the weights' shapes contradict the requested arch."""
    if arch not in ARCH_CHOICES:
        raise BackboneError(f'unknown DINOv2 arch {arch!r}; expected one of {ARCH_CHOICES}')
    if arch == 'auto' or spec.size_name() == arch:
        return
    want = ARCHS[arch]
    raise BackboneError(
        f'{source!r} holds a DINOv2 with hidden size {spec.hidden}, depth {spec.depth}, '
        f'{spec.n_heads} heads, {"SwiGLU" if spec.swiglu else "MLP"} FFN ({spec.size_name()}), '
        f'which contradicts arch {arch!r} (hidden {want.hidden}, depth {want.depth}, '
        f'{want.n_heads} heads); set arch to {spec.size_name()!r} or "auto"')


def hf_config(spec: Dinov2Spec):
    """Return the transformers config (with or without registers) describing ``spec``."""
    from transformers import Dinov2Config, Dinov2WithRegistersConfig

    common = {'hidden_size': spec.hidden, 'num_hidden_layers': spec.depth,
              'num_attention_heads': spec.n_heads, 'mlp_ratio': 4, 'patch_size': PATCH,
              'image_size': spec.grid * PATCH, 'use_swiglu_ffn': spec.swiglu,
              'layerscale_value': 1.0, 'layer_norm_eps': 1e-6, 'qkv_bias': True}
    if spec.registers:
        return Dinov2WithRegistersConfig(num_register_tokens=spec.registers, **common)
    return Dinov2Config(**common)


def _model_class(config):
    from transformers import Dinov2Model, Dinov2WithRegistersModel

    if config.model_type == 'dinov2_with_registers':
        return Dinov2WithRegistersModel
    return Dinov2Model


# ----------------------------------------------------------------------------- loading


def _read_official(path: Path) -> dict[str, torch.Tensor]:
    """Read an official checkpoint (.pth via torch.load, or a .safetensors file)."""
    if path.suffix.lower() == '.onnx':
        raise BackboneError(
            f'{str(path)!r} is an ONNX file; the dinov2 backbone needs PyTorch DINOv2 weights '
            '(HF folder, hub id or dinov2_vit*14_pretrain.pth); use the onnx backbone kind for '
            'ONNX graphs, or ' + how_to_get_weights())
    try:
        if path.suffix.lower() == '.safetensors':
            from safetensors.torch import load_file
            state = load_file(str(path))
        else:
            state = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as err:  # torch/safetensors raise many unrelated types on bad bytes
        raise BackboneError(
            f'{str(path)!r} cannot be read as a PyTorch checkpoint ({load_error_text(err)}); '
            'expected an official DINOv2 .pth (dinov2_vitb14_pretrain.pth) '
            'or a HuggingFace folder; ' + how_to_get_weights()) from err
    return _unwrap(state, path)


def _unwrap(state, path: Path) -> dict[str, torch.Tensor]:
    for key in ('teacher', 'model', 'state_dict'):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor)
                                              for v in state.values()):
        raise BackboneError(f'{str(path)!r} does not hold a state dict of tensors (got '
                            f'{type(state).__name__}); expected dinov2_vit*14_pretrain.pth')
    out = {}
    for key, value in state.items():
        for prefix in ('module.', 'backbone.'):
            key = key[len(prefix):] if key.startswith(prefix) else key
        # Training checkpoints with block_chunks > 0 store blocks.<chunk>.<index>.*.
        key = _CHUNKED_KEY.sub(r'blocks.\1', key)
        out[key] = value.float()
    return out


def _strict_diff(expected: dict[str, tuple], got: dict[str, torch.Tensor]) -> list[str]:
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    mismatched = [f'{k} {tuple(got[k].shape)} != {expected[k]}'
                  for k in sorted(set(expected) & set(got)) if tuple(got[k].shape) != expected[k]]
    problems = []
    for what, keys in (('missing', missing), ('unexpected', unexpected),
                       ('shape mismatch', mismatched)):
        if keys:
            problems.append(f'{len(keys)} {what}: {keys[:5]}')
    return problems


def load_official(path: Path, arch: str):
    """Build an HF model from an official checkpoint with strict key and shape checks."""
    state = _read_official(path)
    spec = spec_from_official(state, str(path))
    check_arch(spec, arch, str(path))
    config = hf_config(spec)
    with torch.device('meta'):
        model = _model_class(config)(config)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    naming = 'v5' if any('.attention.q_proj.' in k for k in expected) else 'hub'
    converted = official_to_hf(state, naming)
    if 'embeddings.mask_token' in expected and 'embeddings.mask_token' not in converted:
        # Unused at inference (masked-image training only); some exports drop it.
        converted['embeddings.mask_token'] = torch.zeros(expected['embeddings.mask_token'])
    problems = _strict_diff(expected, converted)
    if problems:
        raise BackboneError(
            f'{str(path)!r} does not match DINOv2 {spec.name()} (hidden {spec.hidden}, depth '
            f'{spec.depth}, expected from arch {arch!r} and the checkpoint shapes) after '
            f'conversion to HF keys: {"; ".join(problems)}')
    model.load_state_dict(converted, strict=True, assign=True)
    return model, spec


def _spec_from_hf_config(config) -> Dinov2Spec:
    return Dinov2Spec(hidden=config.hidden_size, depth=config.num_hidden_layers,
                      swiglu=bool(config.use_swiglu_ffn), heads=config.num_attention_heads,
                      registers=int(getattr(config, 'num_register_tokens', 0) or 0),
                      grid=int(config.image_size) // int(config.patch_size))


def hf_weight_files(folder: Path) -> list[Path]:
    """Return the weight files transformers loads from a folder (safetensors preferred)."""
    for globs in (HF_WEIGHT_GLOBS[:2], HF_WEIGHT_GLOBS[2:]):
        files = sorted(f for g in globs for f in folder.glob(g))
        if files:
            return files
    return []


def load_hf_folder(folder: Path, arch: str, source: str):
    """Load a HuggingFace-format DINOv2 folder offline and strictly."""
    from transformers import AutoConfig

    if not (folder / 'config.json').is_file() or not hf_weight_files(folder):
        raise BackboneError(
            f'{source!r} is not a HuggingFace DINOv2 folder: expected config.json and '
            f'model.safetensors or pytorch_model.bin in {str(folder)!r}; ' + how_to_get_weights())
    try:
        config = AutoConfig.from_pretrained(folder, local_files_only=True)
    except Exception as err:  # transformers raises ValueError/OSError/JSON errors alike
        raise BackboneError(f'{source!r}: cannot read config.json ({err})') from err
    if config.model_type not in ('dinov2', 'dinov2_with_registers'):
        raise BackboneError(f'{source!r} holds a {config.model_type!r} model; expected model_type '
                            '"dinov2" or "dinov2_with_registers"')
    spec = _spec_from_hf_config(config)
    check_arch(spec, arch, source)
    try:
        model, info = _model_class(config).from_pretrained(
            folder, config=config, local_files_only=True, output_loading_info=True,
            dtype=torch.float32)
    except Exception as err:  # bad bytes, size mismatches: many exception types
        raise BackboneError(f'{source!r}: transformers cannot load the weights '
                            f'({type(err).__name__}: {str(err)[:300]})') from err
    problems = [f'{len(v)} {k}: {sorted(map(str, v))[:5]}' for k, v in info.items() if v]
    if problems:
        raise BackboneError(f'{source!r} does not match DINOv2 {spec.name()} (from its '
                            f'config.json): {"; ".join(problems)}')
    return model, spec


def resolve_weights(weights: str) -> tuple[str, Path]:
    """Classify weights as ('hf', folder) or ('official', file); hub ids use the HF cache."""
    path = Path(weights).expanduser()
    if weights and path.is_dir():
        return 'hf', path
    if weights and path.is_file():
        return 'official', path
    if weights and _HUB_ID.match(weights) and path.suffix.lower() not in ('.pth', '.pt'):
        return 'hf', _cached_snapshot(weights)
    raise BackboneError(
        f'DINOv2 weights {weights!r}: no such file or directory; expected a HuggingFace folder '
        '(config.json + model.safetensors), a hub id such as "facebook/dinov2-base" in the '
        'local HF cache, or an official checkpoint such as dinov2_vitb14_pretrain.pth; '
        + how_to_get_weights())


def _cached_snapshot(repo_id: str) -> Path:
    from huggingface_hub import constants, snapshot_download

    try:
        return Path(snapshot_download(repo_id, local_files_only=True))
    except Exception as err:  # LocalEntryNotFoundError, HFValidationError, OSError
        raise BackboneError(
            f'DINOv2 weights {repo_id!r} are not in the local HF cache '
            f'({constants.HF_HUB_CACHE}) and nothing is downloaded here (local_files_only); '
            + how_to_get_weights()) from err


def weights_digest(files: Sequence[Path], length: int = 12) -> str:
    """Return the first ``length`` hex digits of the sha256 over the files' bytes, in order."""
    sha = hashlib.sha256()
    for file in files:
        with open(file, 'rb') as f:
            for chunk in iter(lambda: f.read(1 << 20), b''):
                sha.update(chunk)
    return sha.hexdigest()[:length]


def parse_layers(layers: Sequence[str] | None, depth: int) -> tuple[int, ...]:
    """Map 'block1'..'blockN' names to 1-based block indices; None or empty means all."""
    if not layers:
        return tuple(range(1, depth + 1))
    indices = []
    for name in layers:
        match = re.fullmatch(r'block(\d+)', str(name))
        if match is None or not 1 <= int(match.group(1)) <= depth:
            raise BackboneError(
                f'unknown DINOv2 layer {name!r}; expected block1..block{depth} (outputs of the '
                f'{depth} transformer blocks, 1-based)')
        indices.append(int(match.group(1)))
    if len(set(indices)) != len(indices):
        raise BackboneError(f'DINOv2 layers {list(layers)!r} name a block twice')
    return tuple(indices)


# ----------------------------------------------------------------------------- backbone


def check_image_size(image_size) -> int:
    """Return image_size as an int or raise ConfigError unless it is a positive multiple of 14."""
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) \
            or image_size < PATCH or image_size % PATCH:
        raise ConfigError(f'backbone.image_size {image_size!r} must be a positive multiple of '
                          f'{PATCH} for DINOv2 (e.g. 224 = 16 x 14 patches, 518)')
    return int(image_size)


def resample_pos_embed(pos: torch.Tensor, side: int, registers: bool) -> torch.Tensor:
    """
    Resample a (1, 1 + M*M, D) position embedding to a side x side grid as DINOv2 does.

    The official code uses bicubic resampling with scale factor (side + 0.1) / M and no
    antialias for the original models, and an exact size with antialias for the register
    models; transformers' Dinov2Model always resamples to an exact size, which gives slightly
    different embeddings, so the official rule is applied once here instead.
    """
    n_pos, dim = pos.shape[1] - 1, pos.shape[2]
    m = int(round(n_pos ** 0.5))
    if side == m:
        return pos
    grid = pos[:, 1:].float().reshape(1, m, m, dim).permute(0, 3, 1, 2)
    if registers:
        grid = F.interpolate(grid, size=(side, side), mode='bicubic', antialias=True)
    else:
        scale = (side + 0.1) / m
        grid = F.interpolate(grid, scale_factor=(scale, scale), mode='bicubic', antialias=False)
    grid = grid.permute(0, 2, 3, 1).reshape(1, side * side, dim)
    return torch.cat((pos[:, :1].float(), grid), dim=1)


def preprocess(images: Sequence[np.ndarray], image_size: int) -> torch.Tensor:
    """Resize RGB uint8 images to image_size^2 (bilinear, antialias), ImageNet-normalise; NCHW."""
    check_images(images)
    size = (image_size, image_size)
    batch = []
    for img in images:
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()
        if x.shape[-2:] != size:
            x = F.interpolate(x, size=size, mode='bilinear', align_corners=False, antialias=True)
        batch.append(x)
    x = torch.cat(batch)
    std = torch.tensor(STD).view(1, 3, 1, 1)
    mean = torch.tensor(MEAN).view(1, 3, 1, 1)
    return (x * (1 / 255.0) - mean) / std


class Dinov2Backbone(Backbone):
    """A frozen DINOv2 ViT/14 whose block outputs are the layers (neurons = hidden size)."""

    def __init__(self, weights: str, arch: str = 'vitb14', layers: list[str] | None = None,
                 image_size: int = 224, threads: int = 0) -> None:
        """Load ``weights`` (HF folder, hub id or official .pth) as ``arch`` ('auto': any)."""
        self.image_size = check_image_size(image_size)
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
            raise ConfigError(f'backbone.threads {threads!r} must be an integer >= 0 '
                              '(0 = library default)')
        if arch not in ARCH_CHOICES:
            raise BackboneError(f'unknown DINOv2 arch {arch!r}; expected one of {ARCH_CHOICES}')
        if threads:
            torch.set_num_threads(threads)
        kind, path = resolve_weights(str(weights))
        if kind == 'hf':
            model, spec = load_hf_folder(path, arch, str(weights))
            files = hf_weight_files(path)
        else:
            model, spec = load_official(path, arch)
            files = [path]
        self._blocks = parse_layers(layers, spec.depth)
        # Blocks past the deepest requested one are never needed: drop them.
        model.encoder.layer = model.encoder.layer[:max(self._blocks)]
        # Resampled once for the fixed input size, so the HF model never resamples it again.
        emb = model.embeddings
        emb.position_embeddings = torch.nn.Parameter(resample_pos_embed(
            emb.position_embeddings.detach(), self.image_size // PATCH, spec.registers > 0))
        self._model = model.eval().requires_grad_(False)
        self.spec = spec
        self.arch = spec.name()
        self.layer_names = tuple(f'block{i}' for i in self._blocks)
        self.neurons_per_layer = (spec.hidden,) * len(self._blocks)
        #: Tokens per image: CLS + registers + (image_size / 14)^2 patches.
        self.n_positions = 1 + spec.registers + (self.image_size // PATCH) ** 2
        self.backbone_id = f'dinov2-{self.arch}:{weights_digest(files)}'
        logger.info('DINOv2 %s loaded from %s (%s layout), %d layers, %d px -> %d tokens',
                    self.arch, path, kind, len(self._blocks), self.image_size, self.n_positions)

    def preprocess(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """Return the normalised NCHW float32 batch the network sees."""
        return preprocess(images, self.image_size)

    def forward(self, images: Sequence[np.ndarray]) -> list[torch.Tensor]:
        """Return one (batch, hidden, tokens) float32 tensor per requested block."""
        pixels = self.preprocess(images)
        with torch.inference_mode():
            out = self._model(pixel_values=pixels, output_hidden_states=True)
        # hidden_states[0] is the embedding output, [i] the output of block i (pre-layernorm).
        # The transpose copy runs outside inference mode so callers get ordinary tensors.
        return [out.hidden_states[i].transpose(1, 2).contiguous() for i in self._blocks]

    def describe(self) -> dict:
        """Return the base description plus arch, image size and token count."""
        return {**super().describe(), 'arch': self.arch, 'image_size': self.image_size,
                'n_positions': self.n_positions}


# ----------------------------------------------------------------------------- test helpers


def _spec_for(arch: str, depth: int | None, hidden: int | None, image_size: int,
              registers: int) -> Dinov2Spec:
    if arch not in ARCHS:
        raise BackboneError(f'unknown DINOv2 arch {arch!r}; expected one of {tuple(ARCHS)}')
    base = ARCHS[arch]
    hidden = base.hidden if hidden is None else int(hidden)
    if hidden <= 0 or hidden % HEAD_DIM or image_size % PATCH:
        raise BackboneError(f'random DINOv2: hidden {hidden} must be a multiple of {HEAD_DIM} '
                            f'and image_size {image_size} a multiple of {PATCH}')
    return Dinov2Spec(hidden=hidden, depth=base.depth if depth is None else int(depth),
                      swiglu=base.swiglu, registers=registers, grid=image_size // PATCH)


def random_official_state_dict(arch: str = 'vitb14', depth: int | None = None,
                               hidden: int | None = None, seed: int = 0,
                               image_size: int = PRETRAIN_SIZE,
                               registers: int = 0) -> dict[str, torch.Tensor]:
    """Return random weights in the official dinov2_vit*14_pretrain.pth key layout."""
    spec = _spec_for(arch, depth, hidden, image_size, registers)
    gen = torch.Generator().manual_seed(seed)
    d, f = spec.hidden, spec.ffn_hidden

    def rand(*shape, scale=1.0, offset=0.0):
        # Uniform with standard deviation ``scale``: several times cheaper than randn.
        half = scale * 3 ** 0.5
        return torch.empty(*shape).uniform_(offset - half, offset + half, generator=gen)

    def linear(name, n_out, n_in):
        return {f'{name}.weight': rand(n_out, n_in, scale=n_in ** -0.5),
                f'{name}.bias': rand(n_out, scale=0.1)}

    def norm(name):
        return {f'{name}.weight': rand(d, scale=0.1, offset=1.0),
                f'{name}.bias': rand(d, scale=0.1)}

    state = {'cls_token': rand(1, 1, d, scale=0.5),
             'pos_embed': rand(1, spec.grid ** 2 + 1, d, scale=0.5),
             'mask_token': rand(1, d, scale=0.5),
             'patch_embed.proj.weight': rand(d, 3, PATCH, PATCH, scale=(3 * PATCH ** 2) ** -0.5),
             'patch_embed.proj.bias': rand(d, scale=0.1)}
    if registers:
        state['register_tokens'] = rand(1, registers, d, scale=0.5)
    for i in range(spec.depth):
        p = f'blocks.{i}.'
        state.update(norm(p + 'norm1'))
        state.update(linear(p + 'attn.qkv', 3 * d, d))
        state.update(linear(p + 'attn.proj', d, d))
        state[p + 'ls1.gamma'] = rand(d, scale=0.1, offset=0.5)
        state.update(norm(p + 'norm2'))
        if spec.swiglu:
            state.update(linear(p + 'mlp.w12', 2 * f, d))
            state.update(linear(p + 'mlp.w3', d, f))
        else:
            state.update(linear(p + 'mlp.fc1', f, d))
            state.update(linear(p + 'mlp.fc2', d, f))
        state[p + 'ls2.gamma'] = rand(d, scale=0.1, offset=0.5)
    state.update(norm('norm'))
    return state


def make_random_dinov2_checkpoint(path, arch: str = 'vitb14', depth: int | None = None,
                                  hidden: int | None = None, seed: int = 0,
                                  image_size: int = PRETRAIN_SIZE, registers: int = 0) -> Path:
    """Write random weights in the official .pth layout (pos_embed for image_size pretraining)."""
    state = random_official_state_dict(arch, depth, hidden, seed, image_size, registers)
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return path


def write_random_hf_dinov2(directory, arch: str = 'vitb14', depth: int | None = None,
                           hidden: int | None = None, seed: int = 0,
                           image_size: int = PRETRAIN_SIZE, registers: int = 0,
                           weights_format: str = 'safetensors') -> Path:
    """
    Write a HF-format folder (hub file layout) holding the same random weights as above.

    Same arguments give the same tensors as :func:`make_random_dinov2_checkpoint`.
    ``weights_format`` is ``'safetensors'`` (model.safetensors) or ``'bin'`` (pytorch_model.bin).
    """
    if weights_format not in ('safetensors', 'bin'):
        raise BackboneError(f'weights_format {weights_format!r}: expected safetensors or bin')
    state = random_official_state_dict(arch, depth, hidden, seed, image_size, registers)
    spec = spec_from_official(state, 'random')
    hub_state = official_to_hf(state, naming='hub')
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    config = hf_config(spec)
    config.architectures = [_model_class(config).__name__]
    with atomic_path(directory / 'config.json') as tmp:
        tmp.write_text(json.dumps(config.to_dict(), indent=2, sort_keys=True))
    if weights_format == 'safetensors':
        from safetensors.torch import save_file
        with atomic_path(directory / 'model.safetensors') as tmp:
            save_file(hub_state, str(tmp), metadata={'format': 'pt'})
    else:
        with atomic_path(directory / 'pytorch_model.bin') as tmp:
            torch.save(hub_state, tmp)
    return directory
