"""Checkpoints are verified on load: a flipped byte (zip CRC), tensors that do not match their stored
digest, random bytes and raw pickles are each one uncut line, exit 2, with PyTorch's warnings inside
it; a checkpoint that cannot be written (a full disk) names the file, exit 1, leaves nothing behind
(issue 29, defects 6, 8 and 9)."""

from __future__ import annotations

import os
import pickle

import pytest
import torch

from hift.errors import CheckpointError, HiftError
from hift.io.checkpoint import read_checkpoint, save_checkpoint, tensors_digest
from test_reliability_eval import cli


def _export(capsys, weights, out):
    """``hift export --format checkpoint OUT --weights W``: (exit code, stdout, stderr lines)."""
    return cli(capsys, "export", "--format", "checkpoint", out, "--weights", weights)


def _flip_one_byte(path, fraction=0.5):
    data = bytearray(path.read_bytes())
    data[int(len(data) * fraction)] ^= 0x01
    path.write_bytes(bytes(data))


def test_hift_checkpoints_carry_a_digest_of_their_tensors(random_checkpoint):
    data = read_checkpoint(random_checkpoint)
    assert data["tensors_sha256"] == tensors_digest(data["state_dict"])


def test_one_flipped_byte_is_refused_in_one_line(random_checkpoint, tmp_path, capsys):
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(random_checkpoint.read_bytes())
    _flip_one_byte(damaged)
    code, out, lines = _export(capsys, damaged, tmp_path / "out.pt")
    assert code == 2 and out == "" and len(lines) == 1, lines
    assert lines[0].startswith(f"hift: error: {damaged}: corrupt checkpoint (the CRC of ") and "refused" in lines[0]
    assert ".tmp" not in lines[0]  # the member is named as in the file, not after its temporary name
    assert not (tmp_path / "out.pt").exists()


def test_tensors_changed_behind_a_valid_zip_are_refused(random_checkpoint, tmp_path):
    data = torch.load(random_checkpoint, weights_only=True)
    key = next(k for k, v in data["state_dict"].items() if v.is_floating_point())
    data["state_dict"][key] = data["state_dict"][key] + 1e-3  # new CRCs, old digest
    altered = tmp_path / "altered.pt"
    torch.save(data, altered)
    with pytest.raises(CheckpointError, match="do not match the digest stored with them"):
        read_checkpoint(altered)


def test_random_bytes_and_a_raw_pickle_are_one_uncut_line(tmp_path, capsys):
    noise = tmp_path / "noise.pt"
    noise.write_bytes(os.urandom(4096))
    raw = tmp_path / "raw.pt"
    with open(raw, "wb") as stream:
        pickle.dump({"state_dict": {"w": [1.0, 2.0]}}, stream, protocol=4)
    for path in (noise, raw):
        code, _, lines = _export(capsys, path, tmp_path / "out.pt")
        assert code == 2 and len(lines) == 1, lines  # PyTorch's UserWarning is not printed before it
        line = lines[0]
        assert line.startswith(f"hift: error: {path}: not a PyTorch checkpoint") and line.endswith(")"), line
        assert "In PyTorch 2.6" not in line and "`w" not in line  # its advice is left out, not cut
    assert "pickle protocol 4" in lines[0]  # the warning's words are in the line


def test_what_a_failed_read_is_called_follows_the_files_start_not_the_error(random_checkpoint, tmp_path, capsys):
    # bytes that make the unpickler raise a UnicodeDecodeError (a ValueError) or an unknown-protocol
    # error: random bytes do either now and then, and they are still not a checkpoint
    odd = {"string.pt": b"X\x04\x00\x00\x00\xe0\xe0\xe0\xe0." + bytes(64), "protocol.pt": b"\x80\xc8" + bytes(64)}
    # files torch.save began: the zip format and the legacy one, each cut short
    legacy = tmp_path / "legacy.pt"
    torch.save({"w": torch.ones(3)}, legacy, _use_new_zipfile_serialization=False)
    cut = {"zip_cut.pt": random_checkpoint.read_bytes()[:5000], "legacy_cut.pt": legacy.read_bytes()[:40]}
    for names, wanted in ((odd, "not a PyTorch checkpoint ("), (cut, "not a readable PyTorch checkpoint (truncated")):
        for name, data in names.items():
            path = tmp_path / name
            path.write_bytes(data)
            code, _, lines = _export(capsys, path, tmp_path / "out.pt")
            assert code == 2 and len(lines) == 1, lines
            assert lines[0].startswith(f"hift: error: {path}: {wanted}"), lines[0]


def test_files_that_are_plainly_something_else_are_named_for_what_they_are(random_checkpoint, tmp_path, capsys):
    onnx = pytest.importorskip("onnx")
    graph = onnx.helper.make_graph([onnx.helper.make_node("Identity", ["x"], ["y"])], "g",
                                   [onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1])],
                                   [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])])
    files = {"empty.pt": (b"", "is empty (0 bytes), not a PyTorch checkpoint"),
             "notes.pt": (b"weights: best.pt\n", "is a text file, not a PyTorch checkpoint"),
             "model.onnx": (onnx.helper.make_model(graph).SerializeToString(), "is an ONNX model"),
             "cut.pt": (random_checkpoint.read_bytes()[:5000], "not a readable PyTorch checkpoint (truncated")}
    for name, (data, wanted) in files.items():
        path = tmp_path / name
        path.write_bytes(data)
        code, _, lines = _export(capsys, path, tmp_path / "out.pt")
        assert code == 2 and len(lines) == 1 and lines[0].startswith(f"hift: error: {path}: {wanted}"), lines
        assert len(lines[0]) < 300, lines[0]  # PyTorch's paragraphs of advice are left out


def test_a_checkpoint_write_that_fails_names_the_file_and_leaves_nothing(random_model, tmp_path, monkeypatch):
    def full_disk(obj, target, *args, **kwargs):  # what PyTorch's writer does on a full disk
        with open(target, "wb") as stream:
            stream.write(b"PK\x03\x04 half")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    monkeypatch.setattr(torch, "save", full_disk)
    monkeypatch.setattr("shutil.disk_usage", lambda folder: _Usage())  # and the folder has no space left
    target = tmp_path / "ckpt" / "latest.pt"
    with pytest.raises(HiftError) as caught:
        save_checkpoint(target, random_model)
    assert str(caught.value) == f"{target}: cannot write the checkpoint (no space left on the device)"
    assert caught.value.exit_code == 1
    assert sorted(p.name for p in target.parent.iterdir()) == []  # no temporary file, no partial file


class _Usage:
    total, used, free = 1 << 20, 1 << 20, 0


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (Linux)")
def test_export_to_dev_full_is_one_line_exit_1(random_checkpoint, capsys):
    code, _, lines = _export(capsys, random_checkpoint, "/dev/full")
    assert code == 1 and len(lines) == 1, lines
    assert lines[0] == "hift: error: /dev/full: cannot write the checkpoint (no space left on the device)", lines
