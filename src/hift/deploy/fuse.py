"""The fast exact HiFT for inference: the same arithmetic as :class:`hift.models.hift.HiFT` in eval
mode, reorganised for speed on one sample at a time.

What changes (none of it changes what is computed, only the order of float operations):
- BatchNorm is folded into the preceding convolution (backbone and down-sampling convolutions);
- the graph is inference-only: no dropout modules, no training branches, batch 1 kept as plain
  (cells, channels) matrices in the transformer;
- convolutions run where each is fastest on a CPU: the stride-1 backbone convolutions through
  NNPACK (FFT for the 5x5 layer, Winograd for the 3x3 ones: 2-3x fewer multiplications than a
  direct convolution, which a GEMM-bound 2-core CPU needs to get past its GEMM peak), the rest
  through oneDNN; depth-wise correlation in channels_last, where oneDNN has a direct kernel
  (the NCHW path with a 10x10 kernel is 50x slower);
- the template branch runs once per target: its features, reshaped into correlation kernels,
  are kept (``set_template``); the position embedding is precomputed;
- query/key projections that share an input are one matrix product, and so are the key/value
  projections of the encoder memory for all decoder layers; the first layers of the two head
  towers are one convolution (their GroupNorm groups do not straddle the two towers);
- the search patch goes from uint8 HWC into a reused float buffer with one conversion.

``FusedHiFT.check_supported(model)`` says which models this covers (the HiFT transformer variants);
``fold_batchnorm`` is the generic part used for any other backbone.
"""

from __future__ import annotations

import copy
import math
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

_TRANSFORMER_VARIANTS = ("hift", "ft", "hft_pe", "hft_rl")


# ---------------------------------------------------------------------------------------------
# BatchNorm folding


def fold_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of ``bn(conv(x))`` as one convolution (eval statistics).

    w' = w * g / sqrt(var + eps), b' = (b - mean) * g / sqrt(var + eps) + beta; computed in float64
    and rounded once, so the folded layer differs from the pair by float32 rounding only.
    """
    weight = conv.weight.detach().double()
    bias = conv.bias.detach().double() if conv.bias is not None else torch.zeros(weight.shape[0], dtype=torch.float64)
    scale = bn.weight.detach().double() / torch.sqrt(bn.running_var.detach().double() + bn.eps)
    folded_weight = weight * scale.reshape(-1, *([1] * (weight.dim() - 1)))
    folded_bias = (bias - bn.running_mean.detach().double()) * scale + bn.bias.detach().double()
    return folded_weight.float(), folded_bias.float()


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every ``Conv2d`` directly followed by a ``BatchNorm2d`` into the convolution (in place,
    recursively); the BatchNorm becomes ``nn.Identity``.

    "Followed" means adjacent in registration order: in an ``nn.Sequential`` that is the data
    flow; in other modules (EfficientNet's ``_expand_conv``/``_bn0`` ...) it is the usual way of
    writing ``bn(conv(x))`` but not a proof of it, so callers check the folded module's output
    against the original (:meth:`FusedHiFT` does)."""
    for child in module.children():
        fold_batchnorm(child)
    names = list(module._modules)
    for first, second in zip(names, names[1:]):
        conv, bn = module._modules[first], module._modules[second]
        if (type(conv) is not nn.ConvTranspose2d and isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)
                and bn.track_running_stats and bn.running_mean is not None and conv.out_channels == bn.num_features):
            weight, bias = fold_conv_bn(conv, bn)
            conv.weight = nn.Parameter(weight, requires_grad=False)
            conv.bias = nn.Parameter(bias, requires_grad=False)
            module._modules[second] = nn.Identity()
    return module


# ---------------------------------------------------------------------------------------------
# Convolution dispatch


def nnpack_usable() -> bool:
    """NNPACK is compiled into this torch build and runs on this CPU."""
    try:
        if not torch.backends.nnpack.is_available():
            return False
        x = torch.zeros(1, 4, 8, 8)
        torch._nnpack_spatial_convolution(x, torch.zeros(4, 4, 3, 3), torch.zeros(4), [0, 0], [1, 1])
        return True
    except Exception:  # an unusable NNPACK just means the oneDNN path
        return False


class _Conv:
    """One convolution with folded weights and the algorithm chosen for it."""

    def __init__(self, weight: torch.Tensor, bias: Optional[torch.Tensor], stride: int = 1, padding: int = 0,
                 algorithm: str = "onednn", channels_last: bool = False):
        self.weight = weight.contiguous(memory_format=torch.channels_last) if channels_last else weight.contiguous()
        self.bias = bias.contiguous() if bias is not None else None
        self.stride = stride
        self.padding = padding
        self.algorithm = algorithm
        self.channels_last = channels_last

    def to(self, device: torch.device) -> "_Conv":
        self.weight = self.weight.to(device)
        self.bias = self.bias.to(device) if self.bias is not None else None
        return self

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.algorithm == "nnpack" and x.device.type == "cpu":
            bias = self.bias if self.bias is not None else torch.zeros(self.weight.shape[0])
            try:
                return torch._nnpack_spatial_convolution(x.contiguous(), self.weight, bias,
                                                         [self.padding, self.padding], [self.stride, self.stride])
            except RuntimeError:  # a shape NNPACK refuses: oneDNN from now on, same arithmetic
                self.algorithm = "onednn"
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding)


def _conv_from(conv: nn.Conv2d, bn: Optional[nn.BatchNorm2d], algorithm: str, channels_last: bool = False) -> _Conv:
    if bn is not None:
        weight, bias = fold_conv_bn(conv, bn)
    else:
        weight = conv.weight.detach().float()
        bias = conv.bias.detach().float() if conv.bias is not None else None
    return _Conv(weight, bias, conv.stride[0], conv.padding[0], algorithm, channels_last)


def max_pool_3x3_stride2(x: torch.Tensor) -> torch.Tensor:
    """``F.max_pool2d(x, 3, 2)`` (no padding) as maxima of strided views, rows then columns: the
    same values (max is exact), 5.8x less CPU time than ATen's NCHW pooling kernel here and
    1.3x less than converting to channels_last for its faster kernel (1 thread, 96x139x139)."""
    out_h = (x.shape[-2] - 3) // 2 + 1
    out_w = (x.shape[-1] - 3) // 2 + 1
    rows = torch.maximum(torch.maximum(x[..., 0:2 * out_h - 1:2, :], x[..., 1:2 * out_h:2, :]),
                         x[..., 2:2 * out_h + 1:2, :])
    return torch.maximum(torch.maximum(rows[..., 0:2 * out_w - 1:2], rows[..., 1:2 * out_w:2]),
                         rows[..., 2:2 * out_w + 1:2])


# ---------------------------------------------------------------------------------------------
# Transformer pieces on (cells, channels) matrices, batch 1


class _Attention:
    """nn.MultiheadAttention (eval, batch 1) on (cells, d_model) matrices."""

    def __init__(self, attention: nn.MultiheadAttention):
        d = attention.embed_dim
        weight = attention.in_proj_weight.detach().float()
        bias = attention.in_proj_bias.detach().float()
        self.heads = attention.num_heads
        self.d = d
        self.w_q, self.w_k, self.w_v = weight[:d].contiguous(), weight[d:2 * d].contiguous(), weight[2 * d:].contiguous()
        self.b_q, self.b_k, self.b_v = bias[:d].contiguous(), bias[d:2 * d].contiguous(), bias[2 * d:].contiguous()
        self.w_qk, self.b_qk = weight[:2 * d].contiguous(), bias[:2 * d].contiguous()
        self.w_qkv, self.b_qkv = weight.contiguous(), bias.contiguous()
        self.w_kv, self.b_kv = weight[d:].contiguous(), bias[d:].contiguous()
        self.w_out = attention.out_proj.weight.detach().float().contiguous()
        self.b_out = attention.out_proj.bias.detach().float().contiguous()

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Projected q (Lq, d), k, v (Lk, d) -> attention output (Lq, d) after out_proj."""
        h, dh = self.heads, self.d // self.heads
        q = q.reshape(q.shape[0], h, dh).transpose(0, 1)
        k = k.reshape(k.shape[0], h, dh).transpose(0, 1)
        v = v.reshape(v.shape[0], h, dh).transpose(0, 1)
        out = F.scaled_dot_product_attention(q[None], k[None], v[None])[0]
        return F.linear(out.transpose(0, 1).reshape(-1, self.d), self.w_out, self.b_out)


def _linear_params(linear: nn.Module) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
    return linear.weight.detach().float().contiguous(), (
        linear.bias.detach().float().contiguous() if linear.bias is not None else None)


def _norm_params(norm: nn.LayerNorm) -> Tuple[torch.Tensor, torch.Tensor, float]:
    return norm.weight.detach().float().contiguous(), norm.bias.detach().float().contiguous(), norm.eps


def _layer_norm(x: torch.Tensor, params) -> torch.Tensor:
    weight, bias, eps = params
    return F.layer_norm(x, (x.shape[-1],), weight, bias, eps)


class _FeedForward:
    def __init__(self, block):
        self.w1, self.b1 = _linear_params(block.linear1)
        self.w2, self.b2 = _linear_params(block.linear2)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(torch.relu_(F.linear(x, self.w1, self.b1)), self.w2, self.b2)


# ---------------------------------------------------------------------------------------------
# The fused network


def _tensor_attributes(obj) -> List[str]:
    return [name for name, value in vars(obj).items() if isinstance(value, torch.Tensor)]


class FusedHiFT:
    """Inference-only HiFT built from a trained :class:`~hift.models.hift.HiFT` (not an nn.Module:
    it holds folded constants, nothing to train).

    ``set_template(patch)`` runs the template branch once; ``predict(patch)`` runs the search branch
    and the head and returns the (cls1, cls2, loc) tensors of one sample. ``extract`` and
    ``head_forward`` mirror the model's own methods (batch 1) so that the stages can be timed.
    """

    def __init__(self, model: nn.Module, device: torch.device | str = "cpu", use_nnpack: Optional[bool] = None):
        self.check_supported(model)
        model = model.eval()
        self.device = torch.device(device)
        config = model.config
        self.config = config
        self.layout = config.modulation_layout
        self.variant = config.variant
        on_cpu = self.device.type == "cpu"
        # nnpack_usable() also initialises NNPACK, which torch does only in is_available().
        self.use_nnpack = bool((use_nnpack is None or use_nnpack) and on_cpu and nnpack_usable())
        self.exemplar_size = 127
        self.instance_size = 287
        with torch.no_grad():
            self._build_backbone(model)
            self._build_head(model)
        self.template_kernels: Optional[List[torch.Tensor]] = None
        self._input_buffers: Dict[Tuple[int, int], torch.Tensor] = {}

    # -- construction -------------------------------------------------------------------------

    @staticmethod
    def check_supported(model: nn.Module) -> None:
        """Raise ValueError when ``model`` is not a network this fast path reproduces."""
        config = getattr(model, "config", None)
        if config is None or getattr(config, "variant", None) not in _TRANSFORMER_VARIANTS:
            variant = getattr(config, "variant", None)
            raise ValueError(f"the fused backend covers the HiFT transformer variants "
                             f"({', '.join(_TRANSFORMER_VARIANTS)}), not {variant!r}; use the eager backend")

    def _build_backbone(self, model) -> None:
        backbone = model.backbone
        from hift.models.backbones.alexnet import AlexNetBN

        self.alexnet = isinstance(backbone, AlexNetBN)
        if self.alexnet:
            nnpack = "nnpack" if self.use_nnpack else "onednn"
            # layer1 (11x11 stride 2 on 3 channels): with NNPACK, as the equivalent stride-1 6x6
            # convolution on the space-to-depth image (12 channels; the kernel zero-padded to 12x12),
            # which NNPACK runs by FFT, 2.2x less CPU time than oneDNN's direct kernel (14 vs 31 ms,
            # 1 thread); otherwise a direct oneDNN convolution in channels_last.
            first = _conv_from(backbone.layer1[0], backbone.layer1[1], "onednn", channels_last=True)
            self.space_to_depth = self.use_nnpack and first.stride == 2 and first.padding == 0
            if self.space_to_depth:
                kernel = first.weight.shape[-1]
                padded = F.pad(first.weight.contiguous(), (0, kernel % 2, 0, kernel % 2))
                first = _Conv(F.pixel_unshuffle(padded, 2), first.bias, 1, 0, "nnpack")
            self.backbone_convs = [
                first,
                _conv_from(backbone.layer2[0], backbone.layer2[1], nnpack),
                _conv_from(backbone.layer3[0], backbone.layer3[1], nnpack),
                _conv_from(backbone.layer4[0], backbone.layer4[1], nnpack),
                _conv_from(backbone.layer5[0], backbone.layer5[1], nnpack),
            ]
            # The template branch runs once per target, so it takes the direct convolutions, whose
            # rounding is closest to the reference: an error there would be a bias shared by every
            # frame (it accumulates in the tracker's state), unlike the per-frame search noise.
            self.template_convs = [_conv_from(getattr(backbone, f"layer{k}")[0], getattr(backbone, f"layer{k}")[1],
                                              "onednn", channels_last=k == 1) for k in range(1, 6)]
            for conv in self.backbone_convs + self.template_convs:
                conv.to(self.device)
            self.generic_backbone = None
        else:
            generic = fold_batchnorm(copy.deepcopy(backbone)).eval().to(self.device)
            if self.device.type == "cpu":
                generic = generic.to(memory_format=torch.channels_last)
            # Folding by registration order is checked here, on a template-sized input: a model
            # whose BatchNorm does not directly follow its neighbour convolution keeps the original.
            probe = torch.Generator().manual_seed(0)
            image = (torch.rand(1, 3, self.exemplar_size, self.exemplar_size, generator=probe) * 255).to(self.device)
            with torch.inference_mode():
                expected = backbone.eval()(image)
                got = generic(image.contiguous(memory_format=torch.channels_last) if self.device.type == "cpu" else image)
            if not all(torch.allclose(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()) + 1e-6)
                       for a, b in zip(got, expected)):
                generic = copy.deepcopy(backbone).eval().to(self.device)
            self.generic_backbone = generic

    def _build_head(self, model) -> None:
        dev = self.device
        # Depth-wise correlation output -> conv 3x3 stride 2 + BN + ReLU (BN folded).
        self.down = [
            _conv_from(seq[0], seq[1], "onednn", channels_last=dev.type == "cpu").to(dev)
            for seq in (model.downsample_high, model.downsample_middle, model.downsample_low)
        ]
        side = 11  # grid of the published sizes; recomputed per call when it differs
        self._position_side = side
        self._position_module = copy.deepcopy(model.position).to(dev).eval()
        self.position = self._position_sequence(side)
        transformer = model.transformer
        self.encoder = []
        for layer in transformer.encoder_layers:
            entry = {
                "attention": _Attention(layer.self_attn),
                "norm_query": _norm_params(layer.norm_query),
                "norm_attention": _norm_params(layer.norm_attention),
                "norm_output": _norm_params(layer.norm_output),
                "ffn": _FeedForward(layer.feed_forward),
                "modulation": None,
            }
            if layer.modulation is not None:
                mod = layer.modulation
                weight = mod.transpose_conv.weight.detach().float()[:, :, 0, 0]  # (2C in, C out)
                entry["modulation"] = {
                    "t_weight": weight.t().contiguous(),  # (C, 2C): out = W^T [A'; B] + b
                    "t_bias": mod.transpose_conv.bias.detach().float().contiguous(),
                    "fc1": mod.fc1.weight.detach().float()[:, :, 0, 0].contiguous(),
                    "fc2": mod.fc2.weight.detach().float()[:, :, 0, 0].contiguous(),
                    "gamma": mod.gamma.detach().float().contiguous(),
                }
            self.encoder.append(entry)
        self.encoder_norm = _norm_params(transformer.encoder_norm)
        self.decoder = []
        for layer in transformer.decoder_layers:
            self.decoder.append({
                "self_attention": _Attention(layer.self_attn),
                "cross_attention": _Attention(layer.cross_attn),
                "norm_self": _norm_params(layer.norm_self),
                "norm_cross": _norm_params(layer.norm_cross),
                "norm_output": _norm_params(layer.norm_output),
                "ffn": _FeedForward(layer.feed_forward),
            })
        # Key/value projections of the memory for every decoder layer in one product.
        self.memory_kv_weight = torch.cat([d["cross_attention"].w_kv for d in self.decoder]).contiguous()
        self.memory_kv_bias = torch.cat([d["cross_attention"].b_kv for d in self.decoder]).contiguous()
        self.decoder_norm = _norm_params(transformer.decoder_norm)
        self._build_towers(model.head)
        self._to_device()

    def _build_towers(self, head) -> None:
        reg, cls = head.regression_tower, head.classification_tower
        cl = self.device.type == "cpu"
        # First layer of both towers: one convolution 192 -> 384; GroupNorm(32) on each half is
        # GroupNorm(64) on the concatenation (groups of 6 channels never cross the halves).
        first_weight = torch.cat([reg[0].weight, cls[0].weight]).detach().float()
        first_bias = torch.cat([reg[0].bias, cls[0].bias]).detach().float()
        self.tower_first = _Conv(first_weight, first_bias, 1, 1, "onednn", cl)
        self.tower_first_norm = (reg[1].num_groups + cls[1].num_groups,
                                 torch.cat([reg[1].weight, cls[1].weight]).detach().float().contiguous(),
                                 torch.cat([reg[1].bias, cls[1].bias]).detach().float().contiguous(), reg[1].eps)
        if reg[1].eps != cls[1].eps or reg[1].num_channels // reg[1].num_groups != cls[1].num_channels // cls[1].num_groups:
            raise ValueError("the two head towers' first GroupNorms differ; use the eager backend")
        self.channels = reg[0].out_channels
        self.towers = []
        for tower in (reg, cls):
            layers = []
            for index in range(3, len(tower), 3):
                conv, norm = tower[index], tower[index + 1]
                layers.append((_Conv(conv.weight.detach().float(), conv.bias.detach().float(), 1, 1, "onednn", cl),
                               (norm.num_groups, norm.weight.detach().float().contiguous(),
                                norm.bias.detach().float().contiguous(), norm.eps)))
            self.towers.append(layers)
        self.box_output = _conv_from(head.box_output, None, "onednn", cl)
        # cls1 (2 channels) and cls2 (1 channel) read the same tower output: one convolution.
        self.class_output = _Conv(torch.cat([head.cls1_output.weight, head.cls2_output.weight]).detach().float(),
                                  torch.cat([head.cls1_output.bias, head.cls2_output.bias]).detach().float(),
                                  1, 1, "onednn", cl)

    def _to_device(self) -> None:
        dev = self.device
        convs = [self.tower_first, self.box_output, self.class_output] + [c for t in self.towers for c, _ in t]
        for conv in convs:
            conv.to(dev)

        def move(value):
            if isinstance(value, torch.Tensor):
                return value.to(dev)
            if isinstance(value, tuple):
                return tuple(move(v) for v in value)
            if isinstance(value, list):
                return [move(v) for v in value]
            if isinstance(value, dict):
                return {k: move(v) for k, v in value.items()}
            if isinstance(value, (_Attention, _FeedForward)):
                for name in _tensor_attributes(value):
                    setattr(value, name, getattr(value, name).to(dev))
                return value
            return value

        self.encoder = move(self.encoder)
        self.decoder = move(self.decoder)
        self.encoder_norm, self.decoder_norm = move(self.encoder_norm), move(self.decoder_norm)
        self.tower_first_norm = move(self.tower_first_norm)
        self.towers = [[(c, move(n)) for c, n in t] for t in self.towers]
        self.memory_kv_weight, self.memory_kv_bias = self.memory_kv_weight.to(dev), self.memory_kv_bias.to(dev)

    def _position_sequence(self, side: int) -> torch.Tensor:
        with torch.no_grad():
            position = self._position_module(side, side)[0]  # (C, H, W)
        return position.reshape(position.shape[0], -1).t().contiguous()  # (cells, C)

    # -- input --------------------------------------------------------------------------------

    def patch_tensor(self, patch: np.ndarray) -> torch.Tensor:
        """uint8 (H, W, 3) BGR -> (1, 3, H, W) float32 view of a reused channels_last buffer."""
        height, width = patch.shape[:2]
        buffer = self._input_buffers.get((height, width))
        if buffer is None:
            buffer = torch.empty((1, height, width, 3), dtype=torch.float32, device=self.device)
            self._input_buffers[(height, width)] = buffer
        source = torch.from_numpy(np.ascontiguousarray(patch))
        buffer[0].copy_(source)  # uint8 -> float32 (and host -> device when not on the CPU)
        return buffer.permute(0, 3, 1, 2)  # NCHW shape, channels_last strides

    # -- network stages ------------------------------------------------------------------------

    def extract(self, image: torch.Tensor, template: bool = False) -> List[torch.Tensor]:
        """Backbone features (high, middle, low) of a (1, 3, H, W) float tensor; ``template=True``
        uses the direct convolutions (see ``_build_backbone``)."""
        if not self.alexnet:
            if self.device.type == "cpu":
                image = image.contiguous(memory_format=torch.channels_last)
            return list(self.generic_backbone(image))
        c1, c2, c3, c4, c5 = self.template_convs if template else self.backbone_convs
        if self.space_to_depth and not template:
            # pad to an even size (the padded row/column meets the kernel's zero row/column)
            image = F.pixel_unshuffle(F.pad(image, (0, image.shape[-1] % 2, 0, image.shape[-2] % 2)), 2)
        # The ReLU after the pool gives the same values on fewer elements.
        x = torch.relu_(max_pool_3x3_stride2(c1(image)))
        x = c2(x.contiguous())
        x = torch.relu_(max_pool_3x3_stride2(x))
        high = torch.relu_(c3(x))
        middle = torch.relu_(c4(high))
        low = c5(middle)
        return [high, middle, low]

    def set_template_features(self, features: Sequence[torch.Tensor]) -> None:
        """Keep the template features as depth-wise correlation kernels (C, 1, h, w)."""
        kernels = []
        for feature in features:
            kernel = feature[:1].reshape(feature.shape[1], 1, feature.shape[2], feature.shape[3])
            if self.device.type == "cpu":
                kernel = kernel.contiguous(memory_format=torch.channels_last)
            kernels.append(kernel.contiguous() if self.device.type != "cpu" else kernel)
        self.template_kernels = kernels

    def template_features(self, patch: np.ndarray) -> List[torch.Tensor]:
        """Backbone features of a template crop (before they become correlation kernels)."""
        with torch.inference_mode():
            return self.extract(self.patch_tensor(patch), template=True)

    def set_template(self, patch: np.ndarray) -> None:
        self.set_template_features(self.template_features(patch))

    def correlate(self, search_features: Sequence[torch.Tensor]) -> List[torch.Tensor]:
        """Depth-wise correlation with the stored template kernels, then down-sampling to the grid."""
        maps = []
        for feature, kernel, down in zip(search_features, self.template_kernels, self.down):
            if self.device.type == "cpu":
                feature = feature.contiguous(memory_format=torch.channels_last)
            correlation = F.conv2d(feature, kernel, groups=kernel.shape[0])
            maps.append(torch.relu_(down(correlation)))
        return maps

    def head_forward(self, search_features: Sequence[torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Correlation, transformer and heads for one search sample: cls1 (1,2,h,w), cls2, loc."""
        if self.template_kernels is None:
            raise RuntimeError("set_template() before head_forward()")
        high, middle, low = self.correlate(search_features)
        channels, height, width = low.shape[1:]
        if height != self._position_side or height != width:
            self.position = self._position_sequence(height) if height == width else None
            self._position_side = height
        position = self.position
        if position is None:
            raise ValueError("the fused backend needs a square output grid")
        # (1, C, H, W) -> (cells, C)
        high = high[0].reshape(channels, -1).t() + position
        middle = middle[0].reshape(channels, -1).t() + position
        low = low[0].reshape(channels, -1).t()
        if self.variant == "hft_pe":
            low = low + position
        memory = high
        for layer in self.encoder:
            memory = self._encoder_layer(layer, memory, middle, height, width)
        memory = _layer_norm(memory, self.encoder_norm)
        memory_kv = F.linear(memory, self.memory_kv_weight, self.memory_kv_bias)
        output = low
        d = channels
        for index, layer in enumerate(self.decoder):
            kv = memory_kv[:, 2 * d * index:2 * d * (index + 1)]
            output = self._decoder_layer(layer, output, kv[:, :d], kv[:, d:])
        output = _layer_norm(output, self.decoder_norm)
        fused = output.t().reshape(1, channels, height, width)
        return self._heads(fused)

    def _encoder_layer(self, layer, high, middle, height, width):
        attention = layer["attention"]
        query = _layer_norm(high + middle, layer["norm_query"])
        qk = F.linear(query, attention.w_qk, attention.b_qk)
        value = F.linear(high, attention.w_v, attention.b_v)
        d = attention.d
        attended = attention.attend(qk[:, :d], qk[:, d:], value)
        attended = _layer_norm(high + attended, layer["norm_attention"])
        modulation = layer["modulation"]
        if modulation is not None:
            attended = self._modulation(modulation, attended, middle)
        return _layer_norm(attended + layer["ffn"](attended), layer["norm_output"])

    def _sequence_to_channels(self, sequence: torch.Tensor) -> torch.Tensor:
        """(cells, C) -> (C, cells): the model's ``sequence_to_map`` for batch 1 (published layout:
        the plain reshape of the (cells, 1, C) buffer, the scrambling the released weights need)."""
        cells, channels = sequence.shape
        if self.layout == "published":
            return sequence.contiguous().reshape(channels, cells)
        return sequence.t()

    def _modulation(self, modulation, attended, middle):
        a_map = self._sequence_to_channels(attended)  # (C, cells)
        b_map = self._sequence_to_channels(middle)
        pooled = b_map.mean(dim=1, keepdim=True)  # GAP over the cells: (C, 1)
        channel_weight = modulation["fc2"] @ torch.relu_(modulation["fc1"] @ pooled)  # (C, 1)
        weight = torch.addmm(modulation["t_bias"][:, None], modulation["t_weight"], torch.cat((a_map, b_map), 0))
        weight = weight * channel_weight
        modulated = a_map + modulation["gamma"] * weight * a_map  # (C, cells)
        return modulated.t()  # map_to_sequence: cells first

    def _decoder_layer(self, layer, target, memory_key, memory_value):
        self_attention = layer["self_attention"]
        d = self_attention.d
        qkv = F.linear(target, self_attention.w_qkv, self_attention.b_qkv)
        attended = self_attention.attend(qkv[:, :d], qkv[:, d:2 * d], qkv[:, 2 * d:])
        target = _layer_norm(target + attended, layer["norm_self"])
        cross = layer["cross_attention"]
        query = F.linear(target, cross.w_q, cross.b_q)
        attended = cross.attend(query, memory_key, memory_value)
        target = _layer_norm(target + attended, layer["norm_cross"])
        return _layer_norm(target + layer["ffn"](target), layer["norm_output"])

    def _heads(self, features: torch.Tensor) -> Dict[str, torch.Tensor]:
        groups, weight, bias, eps = self.tower_first_norm
        both = torch.relu_(F.group_norm(self.tower_first(features), groups, weight, bias, eps))
        c = self.channels
        regression, classification = both[:, :c], both[:, c:]
        outs = []
        for x, layers in zip((regression, classification), self.towers):
            for conv, (groups, weight, bias, eps) in layers:
                x = torch.relu_(F.group_norm(conv(x), groups, weight, bias, eps))
            outs.append(x)
        loc = self.box_output(outs[0])
        classes = self.class_output(outs[1])
        return {"cls1": classes[:, :2], "cls2": classes[:, 2:3], "loc": loc}

