"""One 2-process DDP step (gloo, launched like torchrun: RANK/WORLD_SIZE/LOCAL_RANK/MASTER_* in the
environment) equals one single-process step on the same global batch.

Global batch 2: each DDP rank takes 1 pair; the single process takes both, as 2 micro-batches of
1 (``accumulation_steps=2``), so that BatchNorm statistics are per pair in both runs (they are per
process in DDP, as they were per GPU in the published DataParallel training). Dropout is off (the
ranks' dropout streams differ by design). Tolerance: the step's loss within 1e-6 (relative) and
every updated parameter within 1e-6 (absolute); the two runs differ only in the order of float
additions (gradient all-reduce versus accumulation).
"""

import os
import socket
import subprocess
import sys
import textwrap

import pytest
import torch

from hift.io.checkpoint import read_checkpoint
from hift.training.config import load_train_config
from hift.training.loop import Trainer

SETS = ["batch_size=2", "num_workers=0", "validation.enabled=false", "checkpoint.every_steps=0",
        "checkpoint.keep_epochs=false", "log.progress=false", "log.tensorboard=false", "data.samples_per_epoch=2",
        "epochs=1", "model.dropout=0.0", "schedule.backbone_train_epoch=0", "data.negative=0.0"]

WORKER = textwrap.dedent("""
    import sys, torch
    torch.set_num_threads(1)
    from hift.training.config import load_train_config
    from hift.training.distributed import init_distributed, cleanup
    from hift.training.loop import Trainer
    out, sets = sys.argv[1], sys.argv[2:]
    config = load_train_config("cpu_smoke", sets + ["out_dir=" + out])
    context = init_distributed("cpu")
    assert context.world_size == 2 and context.backend == "gloo", context
    trainer = Trainer(config, context=context)
    for module in trainer.model.modules():  # the modulation layer's own dropout is not a config key
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
    trainer.train(max_steps=1)
    if context.rank == 0:
        torch.save({"loss": trainer.history[0]["total"]}, out + "/loss.pt")
    cleanup(context)
""")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_two_ranks(arguments, timeout):
    """Run ``python ARGUMENTS`` as ranks 0 and 1 of a 2-process gloo group (torchrun's environment);
    fails the test when a rank fails or runs past ``timeout`` seconds."""
    port = _free_port()
    procs = []
    for rank in range(2):
        env = dict(os.environ, RANK=str(rank), WORLD_SIZE="2", LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                   MASTER_PORT=str(port), OMP_NUM_THREADS="1")
        procs.append(subprocess.Popen([sys.executable, *arguments], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    logs = []
    for proc in procs:
        try:
            logs.append(proc.communicate(timeout=timeout)[0])
        except subprocess.TimeoutExpired:
            for p in procs:
                p.kill()
            pytest.fail(f"DDP workers did not finish in {timeout} s")
    assert all(p.returncode == 0 for p in procs), "\n".join(logs)[-3000:]


def test_two_process_gloo_step_matches_single_process(tmp_path):
    torch.set_num_threads(1)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "ddp"
    out.mkdir()
    run_two_ranks([str(script), str(out), *SETS], timeout=180)

    config = load_train_config("cpu_smoke", SETS + [f"out_dir={tmp_path / 'single'}", "accumulation_steps=2"])
    single = Trainer(config)
    for module in single.model.modules():
        if isinstance(module, torch.nn.Dropout):
            module.p = 0.0
    single.train(max_steps=1)

    ddp_loss = torch.load(out / "loss.pt")["loss"]
    assert ddp_loss == pytest.approx(single.history[0]["total"], rel=1e-6)
    ddp_state = read_checkpoint(out / "checkpoints" / "latest.pt")["state_dict"]
    initial = Trainer(load_train_config("cpu_smoke", SETS + [f"out_dir={tmp_path / 'init'}"])).model.state_dict()
    moved = 0
    for name, parameter in single.model.named_parameters():
        torch.testing.assert_close(ddp_state[name], parameter.detach(), rtol=0, atol=1e-6, msg=name)
        moved += not torch.equal(parameter.detach(), initial[name])
    assert moved > 50  # the step really updated the head, the transformer and backbone layers 3-5
