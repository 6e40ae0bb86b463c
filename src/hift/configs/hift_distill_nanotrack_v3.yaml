# HiFT with the narrow head (d_model 64, feed-forward 256, 16 head groups: 0.64 x NanoTrack v2's
# fps on onnxruntime, MODEL.md "Widths for speed") on NanoTrack v3's frozen MobileNetV3-small trunk,
# distilled from NanoTrack v3 itself at scale: every epoch trains on 1,600 new pairs (photos,
# ImageNet sample photos, the 17 training sequences and procedural synthetic clips), whose trunk
# features and teacher maps are cached one data epoch at a time and deleted once trained on
# (feature_cache.rolling with pair_epochs 0). 630 epochs = 1,008,000 distinct pairs; an epoch
# checkpoint every 1,600 pairs gives the distillation-gap curve its points.
#
#   hift train --config hift_distill_nanotrack_v3 --out runs/distill_d64 --threads 2   # from the repository root
#   hift train --out runs/distill_d64 --resume --threads 2                             # continue after any stop
#   hift train --out runs/distill_d64 --resume --set epochs=1260                      # ... and train on more pairs
#
# Held out: Biker, S0310, BMX3, Gull1 (splits/nanotrack_v3_selection_sequences.txt) choose checkpoints
# (scripts/selection_score.sh, scripts/distill_gap.py); DTB70 mini takes part in no choice. Paths are
# relative to the repository root; the teacher is distillation.teacher_weights.
model:
  backbone: nanotrack_v3_mobilenet
  backbone_pretrained: true
  backbone_adjust_channels: 96
  modulation_layout: fixed     # the published reshape would mix the samples of a batch
  variant: hift
  d_model: 64
  num_heads: 4
  feedforward_dim: 256
  head_groups: 16
data:
  samples_per_epoch: 1600     # per epoch; the sources' num_use are their shares (of 4,800)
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
    # scenes are rendered from their seed on demand: 100,000 clips cost no more than 256
    - {kind: synthetic, name: synthetic, seed: 0, num_sequences: 100000, num_frames: 100, frame_range: 60, num_use: 800}
distillation:
  enabled: true
  teacher_weights: ../shared/peers/nanotrack_v3/nanotrackv3_state_dict.pt
  score_weight: 1.0
  box_weight: 2.0
feature_cache: {enabled: true, rolling: true, pair_epochs: 0, shard_pairs: 512, precision: float16}
epochs: 630
batch_size: 32
num_workers: 1
amp: true
device: auto
seed: 0
optimizer: {momentum: 0.9, weight_decay: 0.0001, grad_clip: 10.0}
schedule:
  warmup_epochs: 3
  warmup_start_lr: 0.002
  warmup_end_lr: 0.008
  start_lr: 0.008
  end_lr: 0.0002
  backbone_train_layers: []    # the tracking-trained trunk stays frozen (the cache needs it)
  backbone_train_epoch: 0
  backbone_lr_multiplier: 0.1
  box_output_lr_multiplier: 0.3  # keeps the regression codes inside the +-0.99 clip (see TrainConfig docs)
loss: {loc_weight: 2.4, cls_weight: 1.0, box_loss: iou}
checkpoint: {every_steps: 25, keep_epochs: true}   # 6.4 MB per epoch file
validation: {enabled: false}
log: {every_steps: 10, tensorboard: false}
out_dir: runs/hift_distill_nanotrack_v3
