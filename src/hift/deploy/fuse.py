"""The fast exact HiFT for inference: the ``models/`` network itself, prepared for speed.

:func:`inference_copy` takes any network that ``hift.models`` builds and returns a copy that
computes the same thing (up to float rounding) faster on one sample at a time. Nothing here
says what HiFT computes; everything here is about how fast, one module per job:

- :mod:`hift.deploy.folding`: BatchNorm folded into the convolution before it (checked against
  the unfolded copy on a probe input), 3x3/stride-2 max-pooling on NCHW maps as maxima of strided
  views (ATen's NCHW pooling kernel is several times slower on a CPU), contiguous linear inputs;
- :mod:`hift.deploy.conv_algorithms`: every convolution gets an algorithm per input size
  (:class:`TunedConv`): oneDNN's direct kernels in either memory layout, NNPACK, Winograd
  F(2x2, 3x3) (:mod:`hift.deploy.winograd`) and tiled FFT (:mod:`hift.deploy.fft`);
- :mod:`hift.deploy.tuning`: which one a layer uses is measured on this machine at first use
  (:func:`tune_convolutions`), kept only when it stays within a few times the direct kernel's
  rounding error, chosen again in place for the layers that take most of the time, and the whole
  search step is checked against float64 (:func:`keep_network_accuracy`);
- :mod:`hift.deploy.head_trace`: the head as a frozen TorchScript trace (:func:`trace_head`);
- :mod:`hift.deploy.tuning_cache`: the choices, the network check's outcome and the head trace
  are cached under ``$HIFT_CACHE_DIR`` (default ``~/.cache/hift``) keyed by CPU model, torch
  version, thread count, shapes and model fingerprint, so only a machine's first run measures
  (and says so in one line on stderr).

On a CPU the copy holds its weights and activations in channels_last memory, where oneDNN's
depth-wise and most other kernels are fastest. The backend that uses it
(``hift.deploy.backends.FusedBackend``) runs the template branch once per target with the network
as it is, and the search branch and head with the copy. This module re-exports the names of the
modules above, so ``hift.deploy.fuse`` stays the one import for the fused path.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from hift.deploy.conv_algorithms import (CONV_ALGORITHMS, FFT_ALGORITHMS, FFT_MIN_KERNEL, TunedConv,  # noqa: F401
                                         applicable_algorithms, drop_unused_weight_variants, make_tuned,
                                         nnpack_usable, recorded_convolutions, run_convolution)
from hift.deploy.folding import (ContiguousLinear, StridedMaxPool2d, fold_batchnorm, fold_conv_bn,  # noqa: F401
                                 poolable, strided_max_pool)
from hift.deploy.head_trace import TRACE_TOLERANCE, cached_trace_head, trace_head, trace_key  # noqa: F401
from hift.deploy.tuning import (ERROR_PROBE_SIDE, FALLBACK, IN_PLACE_MARGIN, IN_PLACE_REPEATS,  # noqa: F401
                                IN_PLACE_SHARE, IN_PLACE_SLOWER, MAX_ERROR_RATIO, MIN_SPEED_GAIN,
                                NETWORK_ERROR_FLOOR, NETWORK_ERROR_RATIO, checked_network_accuracy,
                                choose_algorithm, choose_in_place, keep_network_accuracy, measure_algorithms,
                                output_error, tune_convolutions)
from hift.deploy.tuning_cache import (StartupNotice, cache_dir, cpu_flags, cpu_model, layer_signature,  # noqa: F401
                                      machine_key, model_fingerprint)


def inference_copy(model: nn.Module, device: torch.device | str = "cpu", probe_size: int = 127) -> nn.Module:
    """A copy of ``model`` in eval mode on ``device`` with BatchNorm folded, fast pooling, and tuned
    convolutions (each ``direct`` until :func:`tune_convolutions` measures it).

    The folding is checked on a probe image of ``probe_size``: a backbone whose BatchNorm does not
    directly follow its neighbour convolution keeps the unfolded layers (same speed as eager there)."""
    device = torch.device(device)
    model = model.eval()
    fast = copy.deepcopy(model).to(device).eval()
    fast.__dict__.pop("_hift_fingerprint", None)  # the source's; the copy's weights are folded below
    for parameter in fast.parameters():
        parameter.requires_grad_(False)
    folded = fold_batchnorm(copy.deepcopy(fast.backbone)).eval()
    probe = (torch.rand(1, 3, probe_size, probe_size, generator=torch.Generator().manual_seed(0)) * 255).to(device)
    with torch.inference_mode():
        expected, got = fast.backbone(probe), folded(probe)
    if all(torch.allclose(a, b, rtol=1e-4, atol=1e-4 * float(a.abs().max())) for a, b in zip(expected, got)):
        fast.backbone = folded
    for name, module in list(fast.named_children()):
        if name != "backbone":
            fold_batchnorm(module)  # the network's own Sequential blocks (conv, BN, ReLU)
    for module in fast.modules():
        if isinstance(module, nn.Conv2d):
            make_tuned(module)
        elif poolable(module):
            module.__class__ = StridedMaxPool2d
        elif type(module) is nn.Linear:
            module.__class__ = ContiguousLinear
    if device.type == "cpu":
        fast = fast.to(memory_format=torch.channels_last)
    return fast
