# The published HiFT training (ICCV 2021 release): AlexNet-BN backbone, 70 epochs of 600k pairs,
# GLOBAL batch 220 (published: 2 GPUs x 110), SGD momentum 0.9, weight decay 1e-4, gradient clip 10,
# 5 warm-up epochs 0.005 -> 0.01, then log-spaced 0.01 -> 0.0001 as printed, of which the published
# code applied HALF (schedule.lr_scale below); backbone layers 1-2 frozen,
# layers 3-5 trained from epoch 10 at 0.1 x the learning rate; VID (frame range 100), COCO (1),
# GOT-10k (50) and YouTube-BB (3) crop511 caches (build them with `hift prepare`); 5% negatives.
#
#   torchrun --nproc_per_node 2 -m hift.cli.main train --config hift_alexnet_paper \
#       --set data.sources.0.root=/data/vid/crop511 --set data.sources.0.annotation=/data/vid/train.json ...
# (or copy this file and edit the paths; relative paths are taken from the folder of the YAML
# file you pass, or from the current directory for this preset).
#
# One deliberate change: modulation_layout "fixed". The released code turns the encoder sequences
# into maps with a plain reshape that mixes the samples of a batch (see hift.models.config); a
# model trained that way only works at batch 1 with the same scrambling. New runs keep samples
# independent; "published" stays available for the released checkpoints.
#
# Everything else is what the published training code did, checked number for number against one
# step of it (tests/test_training_reference_step.py, shared/reference/train_step.md), including
# its quirks, each under a key with the published value: schedule.lr_scale, data.negative_labels,
# loss.cls1_pooling / cls1_single_positive / loc_decode, optimizer.weight_decay_after_clip,
# backbone_bn_statistics, chunk_pairs, correlation. `hift train --config hift_alexnet_paper --dry-run` prints
# the learning rate of every epoch.
model:
  backbone: alexnet
  backbone_pretrained: false   # AlexNet weights come from init_backbone below
  modulation_layout: fixed
  variant: hift
data:
  samples_per_epoch: 600000
  negative: 0.05
  gray: 0.0
  template: {shift: 4, scale: 0.05, blur: 0.0, flip: 0.0, color: 1.0}
  search: {shift: 64, scale: 0.18, blur: 0.2, flip: 0.0, color: 1.0}
  cls2_label: circular
  negative_labels: published   # a negative pair is labelled from the search object's box, as if positive
                               # (the released label code has no negative branch); "background": no positives
  seed: 0
  sources:
    - {kind: crop511, name: vid, root: train_dataset/vid/crop511, annotation: train_dataset/vid/train.json,
       frame_range: 100, num_use: 100000}
    - {kind: crop511, name: coco, root: train_dataset/coco/crop511, annotation: train_dataset/coco/train2017.json,
       frame_range: 1, num_use: -1}
    - {kind: crop511, name: got10k, root: train_dataset/got10k/crop511, annotation: train_dataset/got10k/train.json,
       frame_range: 50, num_use: 100000}
    - {kind: crop511, name: ytbb, root: train_dataset/yt_bb/crop511, annotation: train_dataset/yt_bb/train.json,
       frame_range: 3, num_use: -1}
epochs: 70
batch_size: 220          # GLOBAL: 110 per process with 2 processes
accumulation_steps: 1
num_workers: 8
amp: true                # CUDA only; ignored on the CPU
device: auto
seed: 0
optimizer:
  momentum: 0.9
  weight_decay: 0.0001
  grad_clip: 10.0
  weight_decay_after_clip: true   # published: SGD adds the decay to the clipped gradient
schedule:
  warmup_epochs: 5
  warmup_start_lr: 0.005
  warmup_end_lr: 0.01
  start_lr: 0.01
  end_lr: 0.0001
  backbone_train_layers: [3, 4, 5]
  backbone_train_epoch: 10
  backbone_lr_multiplier: 0.1
  reset_momentum_on_unfreeze: true
  # 1 = published. If train_log.csv shows the iou column stuck at 1.0 after the first steps, the
  # regression codes went past the +-0.99 clip (no gradient there): restart with 0.1.
  box_output_lr_multiplier: 1.0
  # The published scheduler scales its table by BASE_LR / start_lr = 0.005 / 0.01 = 0.5: its
  # optimizer used 0.0025 at epoch 0 (it printed 0.005), 0.0025 ... 0.00435 in warm-up, then 0.005
  # down to 5e-5. 0.5 reproduces what it did; --set schedule.lr_scale=1.0 gives the printed schedule.
  lr_scale: 0.5
loss:
  loc_weight: 2.4
  cls_weight: 1.0
  cls1_pooling: batch            # published: one mean over all positives, one over all negatives of a chunk
  cls1_single_positive: dropped  # published quirk: a chunk with exactly one positive cell has no positive term
  loc_decode: replace            # published: codes <= -1 / >= 1 become -0.99 / 0.99 (not a clip to +-0.99)
checkpoint:
  every_steps: 1000
  keep_epochs: true
validation:
  enabled: true
  every_epochs: 1
  root: ""               # "" = a fixed synthetic set; or a sequence folder, e.g. a UAV123 subset
  sequences: 8
  frames: 100
log:
  every_steps: 20
  tensorboard: true
# The published run starts from pysot's ImageNet AlexNet-BN (pretrained_models/alexnet-bn.pth; keys
# layer1.0.weight ...): --set init_backbone=/path/alexnet-bn.pth. To fine-tune a released HiFT
# model instead: --set init_weights=/path/first.pth
init_backbone: ""
init_weights: ""
correlation: exact       # published grouped convolution in training ("fft": faster on a CPU, not bit-close)
chunk_pairs: 110         # published DataParallel: loss, cls1 means and BatchNorm statistics per 110 pairs
backbone_bn_statistics: both_passes  # published: template pass, then search pass, both update the running statistics
box_init_distance: 32.0  # start the box regression at valid boxes (see TrainConfig); 0 = PyTorch default init
out_dir: runs/hift_alexnet_paper
