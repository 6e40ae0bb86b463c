"""DataParallel's per-chunk losses under DDP: the published run computed the loss on each GPU's
chunk of 110 pairs and averaged the two; our global batch over 2 DDP ranks is the same step.

The reference batch of 4 pairs (released weights, published modulation layout, epoch 0, dropout
off) is split 2 + 2 over 2 gloo ranks and compared with (a) one process taking the same batch as
two chunks (``chunk_pairs=2``, how one GPU reproduces the published two) and (b) two single-chunk
runs, one per half: the DDP loss is the mean of the two chunk losses (1e-6 relative), its update
equals (a)'s (1e-6 absolute on every parameter), and its BatchNorm running statistics are those
of the first chunk, as DataParallel kept the first GPU's.
"""

import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from hift.training.config import load_train_config
from hift.training.loop import Trainer

from conftest import shared_path
from test_training_ddp import run_two_ranks

TESTS = Path(__file__).resolve().parent

WORKER = textwrap.dedent("""
    import sys, torch, numpy as np
    torch.set_num_threads(1)
    sys.path.insert(0, sys.argv[3])
    from test_training_ddp_chunks import reference_trainer
    from hift.training.distributed import init_distributed, cleanup
    out, weights = sys.argv[1], sys.argv[2]
    context = init_distributed("cpu")
    assert context.world_size == 2 and context.backend == "gloo", context
    trainer = reference_trainer(weights, out, [], context=context)
    trainer.train(max_steps=1)
    if context.rank == 0:
        torch.save({"loss": trainer.history[0]["total"], "state": trainer.model.state_dict()}, out + "/result.pt")
    cleanup(context)
""")


class ReferencePairs(torch.utils.data.Dataset):
    """Pairs ``indices`` of the stored reference batch under our key names."""

    def __init__(self, indices):
        ref = np.load(shared_path("reference", "train_step.npz"))
        self.items = {"template": ref["template"], "search": ref["search"], "cls1_label": ref["label_cls1"],
                      "loc_target": ref["labelxff"], "cls2_target": ref["labelcls2"], "loc_weight": ref["weightxff"]}
        self.indices = list(indices)

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, item):
        index = self.indices[item[1]]
        return {k: v[index] for k, v in self.items.items()}


def reference_trainer(weights, out, sets, indices=range(4), context=None):
    """The paper preset's Trainer on reference pairs ``indices``, dropout off."""
    config = load_train_config("hift_alexnet_paper", [
        "model.modulation_layout=published", f"init_weights={weights}", f"batch_size={len(indices)}", "chunk_pairs=0",
        "num_workers=0", "device=cpu", "amp=false", "validation.enabled=false", "checkpoint.every_steps=0",
        "checkpoint.keep_epochs=false", "log.progress=false", "log.tensorboard=false", "model.dropout=0.0",
        f"out_dir={out}", *sets])
    trainer = Trainer(config, context=context, dataset=ReferencePairs(indices))
    for module in trainer.model.modules():  # the modulation layer's own dropout is not a config key
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
    return trainer


def test_ddp_split_2_plus_2_equals_two_chunks_of_the_published_step(tmp_path, one_torch_thread):
    weights = shared_path("reference", "official_layout_weights.pth")
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "ddp"
    out.mkdir()
    run_two_ranks([str(script), str(out), str(weights), str(TESTS)], timeout=240)
    ddp = torch.load(out / "result.pt")

    chunked = reference_trainer(weights, tmp_path / "chunks", ["chunk_pairs=2"])
    chunked.train(max_steps=1)
    assert ddp["loss"] == pytest.approx(chunked.history[0]["total"], rel=1e-6)
    chunked_state = chunked.model.state_dict()
    for name, parameter in chunked.model.named_parameters():
        np.testing.assert_allclose(ddp["state"][name].numpy(), parameter.detach().numpy(), rtol=0, atol=1e-6,
                                   err_msg=name)

    halves = []
    for indices in ([0, 1], [2, 3]):
        single = reference_trainer(weights, tmp_path / f"half{indices[0]}", [], indices=indices)
        single.train(max_steps=1)
        halves.append(single)
    assert ddp["loss"] == pytest.approx(np.mean([h.history[0]["total"] for h in halves]), rel=1e-6)
    first = halves[0].model.state_dict()
    buffers = [k for k in chunked_state if k.endswith(("running_mean", "running_var"))]
    assert buffers
    for name in buffers:
        np.testing.assert_allclose(ddp["state"][name].numpy(), first[name].numpy(), rtol=0, atol=1e-6, err_msg=name)
