# HiFT on NanoTrack v3's MobileNetV3-small trunk (trained for tracking on six large datasets by
# NanoTrack's authors, Apache-2.0): the trunk frozen, the adjust neck, correlation down-sampling,
# transformer and heads trained on ../shared/data/train on a 2-core CPU, with NanoTrack v3 itself
# as a distillation teacher beside the ground-truth labels. This is the first stage of the
# candidate default model described in MODEL.md ("HiFT on NanoTrack v3's trunk"); it was measured
# and not shipped (it scores below the shipped model on the selection set). MODEL.md has the
# second stage, the choices and the numbers.
#
#   hift train --config hift_nanotrack_v3 --out runs/nanotrack_v3            # from the repository root
#   hift train --out runs/nanotrack_v3 --resume                              # continue after a stop
#
# Sequences are named, not picked by position: training uses the 17 of
# splits/nanotrack_v3_train_sequences.txt; Biker, S0310, BMX3 and Gull1
# (splits/nanotrack_v3_selection_sequences.txt) are held out for choosing checkpoints and tracker
# parameters. DTB70 mini (Gull2, MountainBike6, Surfing06) takes part in no choice. Paths are
# relative to the repository root; the trunk's weights are found at $HIFT_NANOTRACK_V3_DIR (or set
# model.backbone_weights).
model:
  backbone: nanotrack_v3_mobilenet
  backbone_pretrained: true
  backbone_adjust_channels: 96
  modulation_layout: fixed     # the published reshape would mix the samples of a batch
  variant: hift
  d_model: 128
  num_heads: 4
  feedforward_dim: 512
  head_groups: 32
data:
  samples_per_epoch: 4800
  negative: 0.1
  gray: 0.05
  template: {shift: 4, scale: 0.05, blur: 0.0, flip: 0.0, color: 1.0}
  search: {shift: 64, scale: 0.18, blur: 0.2, flip: 0.0, color: 1.0}
  cls2_label: circular
  seed: 0
  sources:
    - {kind: image_boxes, name: photos, annotation: ../shared/data/train/images/annotations.json, num_use: 1500}
    - {kind: images, name: imagenet_sample, annotation: ../shared/data/train/imagenet_sample/index.json, num_use: 600}
    - {kind: sequences, name: sequences, root: ../shared/data/train/sequences,
       split: src/hift/configs/splits/nanotrack_v3_train_sequences.txt, frame_range: 30, num_use: 1900}
    - {kind: synthetic, name: synthetic, seed: 0, num_sequences: 256, num_frames: 100, frame_range: 60, num_use: 800}
distillation: {enabled: true, score_weight: 1.0, box_weight: 1.0}
epochs: 3
batch_size: 32
num_workers: 1
amp: true
device: auto
seed: 0
optimizer: {momentum: 0.9, weight_decay: 0.0001, grad_clip: 10.0}
schedule:
  warmup_epochs: 1
  warmup_start_lr: 0.005
  warmup_end_lr: 0.01
  start_lr: 0.01
  end_lr: 0.0005
  backbone_train_layers: []    # the tracking-trained trunk stays frozen
  backbone_train_epoch: 0
  backbone_lr_multiplier: 0.1
  box_output_lr_multiplier: 0.1  # keeps the regression codes inside the +-0.99 clip (see TrainConfig docs)
loss: {loc_weight: 2.4, cls_weight: 1.0, box_loss: iou}
checkpoint: {every_steps: 50, keep_epochs: true}
validation: {enabled: false}
log: {every_steps: 10, tensorboard: false}
out_dir: runs/hift_nanotrack_v3
